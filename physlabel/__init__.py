"""physlabel: dense physical-property pseudo-labels for object images."""
import os as _os

# OpenCV reads EXR depth (ABO renders) only when this is set before cv2 is first imported.
_os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

__version__ = "0.1.0"
