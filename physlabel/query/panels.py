"""The three-panel query image: whole object | part highlighted | tight crop of the part.

Per view, the whole-object panel, its dimmed copy (and their JPEG encodings) and the part
map at panel resolution are made once, in BGR, the order the JPEG encoder takes; each
part then costs a select and a contour inside the part's box, one crop, and the encoding
of the crop and of the MCU rows its highlight touched (benchmarks/bench_query.py).
"""
from __future__ import annotations

import cv2
import numpy as np

from physlabel.imageio import part_ids_in
from physlabel.query.jpeg_rows import MCU, JpegRows, encode_rows, splice

DIM = 0.35  # brightness kept by the other parts in the highlighted panel
OUTLINE = (255, 40, 40)  # RGB
_OUTLINE_BGR = OUTLINE[::-1]
SEPARATOR = 2  # white columns between panels


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    return None if w == 0 else (x, y, x + w, y + h)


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
    """Three-panel images for every part of one view, side by side (3 x panel wide; the
    last SEPARATOR columns of the first two panels are white)."""

    def __init__(self, bgr: np.ndarray, parts: np.ndarray, *, foreground: np.ndarray | None = None,
                 panel: int = 336, margin: float = 0.15):
        self.bgr, self.panel, self.margin = bgr, panel, margin
        # uint8 ids where they fit: the per-part comparisons read a quarter of the bytes
        small = parts.dtype == np.uint8 or 0 <= parts.min(initial=0) and parts.max(initial=0) < 256
        self.parts = parts.astype(np.uint8, copy=False) if small else parts
        obj = foreground if foreground is not None else parts > 0
        self.obj_square = _square(_bbox(obj | (parts > 0)), parts.shape, 0.05)
        self.whole = _crop(bgr, self.obj_square, panel)
        self.dimmed = cv2.convertScaleAbs(self.whole, alpha=DIM, beta=255 * (1 - DIM) * 0.3)
        # both with the separator in place, so neither needs a copy to be encoded or restored
        # from: the highlighted panel's part pixels come from `whole` and its separator is
        # whitened after each part anyway
        self.whole[:, panel - SEPARATOR:] = 255
        self.dimmed[:, panel - SEPARATOR:] = 255
        self.small_parts = _crop(self.parts, self.obj_square, panel, fill=0, interpolation=cv2.INTER_NEAREST)
        # the highlighted panel, reused: only the last part's box is restored
        self.highlighted = self.dimmed.copy()
        self._dirty: tuple[int, int, int, int] | None = None  # the box the last part changed
        self._changed: tuple[int, int] | None = None  # rows (y0, y1) of the highlighted panel the current part changed
        self._thickness = max(1, panel // 150)
        # quality -> the JPEG runs of the first panel and of the dimmed one (per view)
        self._first_rows: dict[int, tuple[JpegRows, JpegRows]] = {}

    def part_ids(self) -> list[int]:
        """The ids (> 0) present in the view, ascending."""
        return part_ids_in(self.parts)

    @classmethod
    def from_rgb(cls, rgb: np.ndarray, parts: np.ndarray, **kw) -> "PanelComposer":
        return cls(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), parts, **kw)

    def _fill(self, part_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The highlighted and crop panels (BGR) for one part; valid until the next call."""
        p = self.panel
        highlighted = self.highlighted
        if self._dirty is not None:
            x0, y0, x1, y1 = self._dirty
            highlighted[y0:y1, x0:x1] = self.dimmed[y0:y1, x0:x1]
        small = self.small_parts == part_id
        box = _bbox(small)
        self._changed = None
        if box is not None:  # the select and the contour need only the part's box
            x0, y0, x1, y1 = box
            inside = small[y0:y1, x0:x1].view(np.uint8)
            # in place, into the view of the buffer (numpy's masked copyto is ~100x slower)
            cv2.copyTo(self.whole[y0:y1, x0:x1], inside, highlighted[y0:y1, x0:x1])
            contours, _ = cv2.findContours(inside, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
            cv2.drawContours(highlighted, contours, -1, _OUTLINE_BGR, self._thickness)
            grow = self._thickness + 1  # the outline reaches past the box
            self._dirty = (max(x0 - grow, 0), max(y0 - grow, 0), min(x1 + grow, p), min(y1 + grow, p))
            self._changed = self._dirty[1], self._dirty[3]
            highlighted[:, p - SEPARATOR:] = 255
        square = _square(_bbox(self.parts == part_id), self.parts.shape, self.margin)
        return highlighted, _crop(self.bgr, square, p)

    def compose(self, part_id: int) -> np.ndarray:
        """panel x 3 panel x 3 uint8 RGB (a new array)."""
        return cv2.cvtColor(np.hstack([self.whole, *self._fill(part_id)]), cv2.COLOR_BGR2RGB)

    def encoded(self, part_id: int, fmt: str = "jpeg", quality: int = 90) -> tuple[bytes, str]:
        """The part's three-panel image, encoded: what the query stage sends. A JPEG of
        whole MCUs is spliced (query/jpeg_rows.py) from the first panel's runs and the
        dimmed panel's, both encoded once per view, with only the MCU rows the highlight
        changed and the crop encoded per part: the same bytes as encoding the whole canvas."""
        highlighted, crop = self._fill(part_id)
        p = self.panel
        if fmt != "jpeg" or p % MCU:
            return _encode_bgr(np.hstack([self.whole, highlighted, crop]), fmt, quality)
        if quality not in self._first_rows:
            self._first_rows[quality] = encode_rows(self.whole, p, quality), encode_rows(self.dimmed, p, quality)
        first, dimmed = self._first_rows[quality]
        runs = dimmed.runs
        if self._changed is not None:
            r0, r1 = self._changed[0] // MCU, -(-self._changed[1] // MCU)
            runs = runs[:r0] + encode_rows(highlighted[r0 * MCU:r1 * MCU], p, quality).runs + runs[r1:]
        spliced = JpegRows(header=dimmed.header, width_at=dimmed.width_at, runs=runs)
        return splice([first, spliced, encode_rows(crop, p, quality)], [1, 1, 1]), "image/jpeg"


def compose_panels(rgb: np.ndarray, parts: np.ndarray, part_id: int, **kw) -> np.ndarray:
    return PanelComposer.from_rgb(rgb, parts, **kw).compose(part_id)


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
