"""physlabel: dense physical-property pseudo-labels for object images."""

__version__ = "0.1.0"
