"""The three-panel query image: whole object | part highlighted | tight crop of the part.

Per view, the whole-object panel, its dimmed copy, the part map at panel resolution and
the canvas (whole panel and separators in place) are made once, in BGR, the order the
JPEG encoder takes; each part then costs a select and a contour inside the part's box,
one crop and one encode (benchmarks/bench_query.py).
"""
from __future__ import annotations

import cv2
import numpy as np

DIM = 0.35  # brightness kept by the other parts in the highlighted panel
OUTLINE = (255, 40, 40)  # RGB
_OUTLINE_BGR = OUTLINE[::-1]


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def _square(box: tuple[int, int, int, int] | None, shape: tuple[int, int], margin: float) -> tuple[int, int, int]:
    """(x, y, side) of a square around the box with a relative margin."""
    if box is None:
        return 0, 0, max(shape)
    x0, y0, x1, y1 = box
    side = int(np.ceil(max(x1 - x0, y1 - y0) * (1 + 2 * margin))) + 2
    return int(round((x0 + x1 - side) / 2)), int(round((y0 + y1 - side) / 2)), side


def _crop(image: np.ndarray, square: tuple[int, int, int], size: int, *, fill: int = 255,
          interpolation: int | None = None) -> np.ndarray:
    """Square crop (padded with `fill` outside the image), resized to size x size."""
    x, y, side = square
    H, W = image.shape[:2]
    if interpolation is None:  # area averaging only where linear would alias (OpenCV's is slow off 2x)
        interpolation = cv2.INTER_AREA if side > 2 * size else cv2.INTER_LINEAR
    if x >= 0 and y >= 0 and x + side <= W and y + side <= H:  # inside: no padded copy
        return cv2.resize(image[y:y + side, x:x + side], (size, size), interpolation=interpolation)
    out = np.full((side, side) + image.shape[2:], fill, dtype=image.dtype)
    sx0, sy0, sx1, sy1 = max(x, 0), max(y, 0), min(x + side, W), min(y + side, H)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y:sy1 - y, sx0 - x:sx1 - x] = image[sy0:sy1, sx0:sx1]
    return cv2.resize(out, (size, size), interpolation=interpolation)


class PanelComposer:
    """Three-panel images for every part of one view."""

    def __init__(self, rgb: np.ndarray, parts: np.ndarray, *, foreground: np.ndarray | None = None,
                 panel: int = 336, margin: float = 0.15):
        self.parts, self.panel, self.margin = parts, panel, margin
        self.bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)  # once a view, not once a part
        obj = foreground if foreground is not None else parts > 0
        self.obj_square = _square(_bbox(obj | (parts > 0)), parts.shape, 0.05)
        self.whole = _crop(self.bgr, self.obj_square, panel)
        self.dimmed = cv2.convertScaleAbs(self.whole, alpha=DIM, beta=255 * (1 - DIM) * 0.3)
        self.small_parts = _crop(parts.astype(np.int32), self.obj_square, panel, fill=0,
                                 interpolation=cv2.INTER_NEAREST)
        self.canvas = np.full((panel, 3 * panel + 4, 3), 255, np.uint8)
        self.canvas[:, :panel] = self.whole
        self._thickness = max(1, panel // 150)

    def _fill(self, part_id: int) -> np.ndarray:
        """The canvas (BGR) for one part; valid until the next call."""
        p = self.panel
        highlighted = self.dimmed.copy()
        small = self.small_parts == part_id
        box = _bbox(small)
        if box is not None:  # the select and the contour need only the part's box
            x0, y0, x1, y1 = box
            inside = small[y0:y1, x0:x1]
            np.copyto(highlighted[y0:y1, x0:x1], self.whole[y0:y1, x0:x1], where=inside[:, :, None])
            contours, _ = cv2.findContours(inside.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE,
                                           offset=(x0, y0))
            cv2.drawContours(highlighted, contours, -1, _OUTLINE_BGR, self._thickness)
        self.canvas[:, p + 2:2 * p + 2] = highlighted
        square = _square(_bbox(self.parts == part_id), self.parts.shape, self.margin)
        self.canvas[:, 2 * p + 4:] = _crop(self.bgr, square, p)
        return self.canvas

    def compose(self, part_id: int) -> np.ndarray:
        """panel x (3 * panel + 4) x 3 uint8 RGB (a new array)."""
        return cv2.cvtColor(self._fill(part_id), cv2.COLOR_BGR2RGB)

    def encoded(self, part_id: int, fmt: str = "jpeg", quality: int = 90) -> tuple[bytes, str]:
        """The part's three-panel image, encoded: what the query stage sends."""
        return _encode_bgr(self._fill(part_id), fmt, quality)


def compose_panels(rgb: np.ndarray, parts: np.ndarray, part_id: int, **kw) -> np.ndarray:
    return PanelComposer(rgb, parts, **kw).compose(part_id)


def encode(image: np.ndarray, fmt: str = "jpeg", quality: int = 90) -> tuple[bytes, str]:
    """Encoded bytes and MIME type of an RGB image (JPEG is smaller to send; PNG is lossless)."""
    return _encode_bgr(cv2.cvtColor(image, cv2.COLOR_RGB2BGR), fmt, quality)


def _encode_bgr(bgr: np.ndarray, fmt: str, quality: int) -> tuple[bytes, str]:
    if fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        mime = "image/png"
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        mime = "image/jpeg"
    if not ok:
        raise ValueError("panel encoding failed")
    return buf.tobytes(), mime
