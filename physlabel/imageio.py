"""Reading view images, masks and depth strictly, with one-line reasons for bad files."""
from __future__ import annotations

import io
import stat
import struct
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from physlabel.errors import ItemError

MAX_PIXELS = 64_000_000  # larger views are refused, not silently resized
MIN_SIDE = 16
# Formats whose bytes go into the shards unchanged (when 8-bit RGB/RGBA); others are re-encoded.
_REUSABLE = {("PNG", "RGB"), ("PNG", "RGBA"), ("JPEG", "RGB")}


@dataclass
class LoadedImage:
    rgb: np.ndarray  # H x W x 3 uint8
    alpha: np.ndarray | None  # H x W uint8, None when the file has none
    data: bytes  # encoded bytes to store (the original when reusable)
    ext: str  # ".png" or ".jpg", matching `data`
    reencoded: bool  # True when `data` is not the original file

    @property
    def size(self) -> tuple[int, int]:
        return self.rgb.shape[1], self.rgb.shape[0]


def _exif_orientation(im: Image.Image) -> int:
    """The EXIF orientation tag (1 = as stored; 2-8 = mirrored and/or turned), 1 when absent
    or unreadable."""
    try:
        value = im.getexif().get(0x0112, 1)
    except (OSError, SyntaxError, ValueError):
        return 1
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


def _png_bit_depth(data: bytes) -> int:
    return data[24] if len(data) > 25 and data[:8] == b"\x89PNG\r\n\x1a\n" else 8


def load_image(path: str | Path, *, max_pixels: int = MAX_PIXELS, data: bytes | None = None) -> LoadedImage:
    """Decode fully (so truncated files fail here, not in training) and normalise to 8-bit RGB.
    `data`: the file's bytes when the caller has read them (ingest reads every source file
    itself, under its containment checks); `path` then only names the file."""
    path = Path(path)
    if data is None:
        try:
            if not stat.S_ISREG(path.stat().st_mode):  # a FIFO or device would be read forever
                raise ItemError(f"image {path.name} is not a regular file")
            data = path.read_bytes()
        except FileNotFoundError:
            raise ItemError(f"missing image {path.name}") from None
    if not data:
        raise ItemError(f"image {path.name} is empty (0 bytes)")
    Image.MAX_IMAGE_PIXELS = None  # we apply our own, clearer limit below
    try:
        im = Image.open(io.BytesIO(data))
        w, h = im.size
        if w * h > max_pixels:
            raise ItemError(f"image {path.name} is too large ({w}x{h} > {max_pixels} pixels)")
        if min(w, h) < MIN_SIDE:
            raise ItemError(f"image {path.name} is too small ({w}x{h}; need at least {MIN_SIDE} px a side)")
        im.load()
        frames = _full_frames(im)  # after load: counting seeks through the file
    except ItemError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, TypeError, struct.error, EOFError) as exc:
        # (PIL raises the last three for a damaged frame index or a cut-short animation)
        raise ItemError(f"image {path.name} is unreadable or truncated ({exc or type(exc).__name__})") from None
    fmt, mode = im.format, im.mode
    # an MPO (a phone's JPEG with a preview or a second eye appended) is its first image by
    # definition; other files of several full-size frames (an animation, a multi-page TIFF)
    # have no one image to take, and the first frame is no silent answer
    if frames > 1 and fmt != "MPO":
        raise ItemError(f"image {path.name} holds {frames} frames (an animation or several pages); "
                        "give one still image")
    if mode == "F" or mode == "I" and not _within_16_bits(np.asarray(im)):
        # (PIL opens some 16-bit PNGs as "I": those fit, and are scaled below)
        raise ItemError(f"image {path.name} holds {'floating-point' if mode == 'F' else '32-bit'} values "
                        "(a depth or data map?), not an 8- or 16-bit image")
    reusable = (fmt, mode) in _REUSABLE and _png_bit_depth(data) == 8
    if _exif_orientation(im) != 1:
        # a phone photo stored sideways with an EXIF orientation tag: OpenCV's decoder turns
        # it upright and PIL's (as `datasets` reads shards) does not, so the pixels are turned
        # here, as every viewer shows them, and stored re-encoded without the tag
        try:
            im = ImageOps.exif_transpose(im)
        except (OSError, SyntaxError, ValueError) as exc:
            raise ItemError(f"image {path.name} has an unreadable EXIF orientation ({exc})") from None
        reusable = False
    alpha = None
    if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in im.info):
        rgba = im.convert("RGBA")
        alpha = np.asarray(rgba)[:, :, 3].copy()
        rgb = np.asarray(rgba.convert("RGB"))
    elif mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(im, dtype=np.uint32)
        peak = 65535 if arr.max(initial=0) > 255 else 255
        gray = (arr * 255 // peak).astype(np.uint8)
        rgb = np.repeat(gray[:, :, None], 3, axis=2)
    else:
        rgb = np.asarray(im.convert("RGB"))
    if reusable:
        ext = ".png" if fmt == "PNG" else ".jpg"
        return LoadedImage(rgb=rgb, alpha=alpha, data=data, ext=ext, reencoded=False)
    stack = rgb if alpha is None else np.dstack([rgb, alpha])
    code = cv2.COLOR_RGB2BGR if alpha is None else cv2.COLOR_RGBA2BGRA
    ok, buf = cv2.imencode(".png", cv2.cvtColor(stack, code))
    if not ok:
        raise ItemError(f"image {path.name} could not be re-encoded")
    return LoadedImage(rgb=rgb, alpha=alpha, data=buf.tobytes(), ext=".png", reencoded=True)


def _within_16_bits(values: np.ndarray) -> bool:
    return values.size == 0 or 0 <= int(values.min()) and int(values.max()) <= 65535


def _full_frames(im: Image.Image) -> int:
    """Frames of full size: a TIFF's reduced-resolution pages (a thumbnail, the levels of a
    pyramid, flagged in NewSubfileType) are copies of its image, not more images."""
    frames = getattr(im, "n_frames", 1)
    if frames == 1 or im.format != "TIFF":
        return frames
    full = 0
    for i in range(frames):
        im.seek(i)
        full += not int(im.tag_v2.get(254, 0)) & 1
    im.seek(0)
    return full


def decode_bgr(data: bytes) -> np.ndarray:
    """H x W x 3 uint8 BGR (OpenCV's order) from encoded bytes stored in a workspace."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ItemError("stored image is not decodable")
    return img


def decode_rgb(data: bytes) -> np.ndarray:
    """H x W x 3 uint8 RGB from encoded bytes stored in a workspace."""
    return cv2.cvtColor(decode_bgr(data), cv2.COLOR_BGR2RGB)


def read_rgb(path: str | Path) -> np.ndarray:
    return decode_rgb(Path(path).read_bytes())


def read_bgr(path: str | Path) -> np.ndarray:
    return decode_bgr(Path(path).read_bytes())


def _imread(path: Path, data: bytes | None, flags: int) -> np.ndarray | None:
    """cv2.imread, or the same decode of bytes already read (see load_image's `data`)."""
    if data is None:
        return cv2.imread(str(path), flags)
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None


def load_mask(path: str | Path, size: tuple[int, int] | None = None, threshold: int = 0, *,
              data: bytes | None = None) -> np.ndarray:
    """Boolean mask (value > threshold) of a PNG/JPEG mask, checked against the view size."""
    path = Path(path)
    img = _imread(path, data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ItemError(f"mask {path.name} is missing or unreadable")
    if img.ndim == 3:
        img = img.max(axis=2)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise ItemError(f"mask {path.name} is {img.shape[1]}x{img.shape[0]}, view is {size[0]}x{size[1]}")
    return img > threshold


def check_same_size(what: str, image: np.ndarray, other: np.ndarray, other_name: str) -> None:
    """ItemError when a map stored beside an image (its part map, its depth) is not the
    image's size: a file replaced by hand, or from another view."""
    if image.shape[:2] != other.shape[:2]:
        raise ItemError(f"{what}: {other_name} is {other.shape[1]}x{other.shape[0]}, "
                        f"the image is {image.shape[1]}x{image.shape[0]}")


def read_label_png(path: str | Path, *, data: bytes | None = None, stored_dtype: bool = False) -> np.ndarray:
    """An integer id map (uint8/uint16 PNG) as int32, or as stored (`stored_dtype`: for
    callers that only compare and look up ids, a quarter of the bytes)."""
    img = _imread(Path(path), data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ItemError(f"id map {Path(path).name} is missing or unreadable")
    if img.ndim == 3:
        raise ItemError(f"id map {Path(path).name} must be single-channel")
    return img if stored_dtype else img.astype(np.int32)


def ids_in(ids: np.ndarray, mask: np.ndarray | None = None) -> list[int]:
    """The distinct values of a non-negative integer id map (where `mask`), ascending: a
    histogram pass, where np.unique sorts or hashes every pixel (about 10 ms on a 512 x 512
    int32 map on this project's machine, against under 1 ms)."""
    if mask is not None and mask.dtype != np.uint8:
        mask = mask.view(np.uint8) if mask.dtype == bool else (mask > 0).view(np.uint8)
    if ids.dtype == np.uint8:
        counts = cv2.calcHist([ids], [0], mask, [256], [0, 256]).ravel()
    else:
        flat = ids.ravel() if mask is None else ids[mask > 0]
        if flat.size and int(flat.min()) < 0:
            raise ValueError("id maps hold no negative ids")
        counts = np.bincount(flat)
    return [int(i) for i in np.flatnonzero(counts)]


def part_ids_in(parts: np.ndarray) -> list[int]:
    """The part ids of a part map (0 = no part), ascending."""
    return [i for i in ids_in(parts) if i > 0]


# Id maps are piecewise constant: unfiltered rows, deflated at level 3. Most of a row
# repeats the row above, and zlib's default matching finds that copy one row back, which
# inflate copies in word-sized steps; the run-length strategy (every match one byte back,
# copied a byte at a time) made files about 40 % smaller (3 kB against 1.8 kB at 512 px)
# but 2.7x as slow to read, and every map is read more often than written (query, refine,
# rasterize, each training epoch). OpenCV's default (adaptive filters) reads 4.8x as slow
# (python benchmarks/bench_label_png.py).
_LABEL_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 3, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE,
              cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_DEFAULT]


def is_plain_8bit_png(data: bytes) -> bool:
    """True for a non-interlaced 8-bit greyscale PNG (its IHDR), as write_label_png writes
    maps below 256 ids: every reader decodes such bytes to the same uint8 values."""
    return (len(data) > 29 and data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
            and data[24] == 8 and data[25] == 0 and data[28] == 0)


def write_label_png(ids: np.ndarray) -> bytes:
    dtype = np.uint8 if int(ids.max(initial=0)) < 256 else np.uint16
    ok, buf = cv2.imencode(".png", ids.astype(dtype, copy=False), _LABEL_PNG)
    if not ok:
        raise ItemError("id map could not be encoded")
    return buf.tobytes()


# numpy parses a .npy header with ast.literal_eval, and CPython's ast module before 3.11.8
# is not thread-safe (SystemError "AST constructor recursion depth mismatch" when threads
# parse at once, seen in refine's object threads): one header at a time.
_NPY_HEADER_LOCK = threading.Lock()


def load_depth(path: str | Path, size: tuple[int, int] | None = None, *,
               invalid_above: float | None = None, data: bytes | None = None) -> np.ndarray:
    """Metric depth in metres (float32); 0 where unknown. .npy (m), .png (uint16 mm), .exr (m)."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            with _NPY_HEADER_LOCK:
                depth = np.load(path if data is None else io.BytesIO(data), allow_pickle=False)
        elif suffix == ".png":
            raw = _imread(path, data, cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16:
                raise ItemError(f"depth {path.name} must be a uint16 PNG in millimetres")
            depth = raw.astype(np.float32) / 1000.0
        elif suffix == ".exr":
            depth = _imread(path, data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
            if depth is None:
                raise ItemError(f"depth {path.name} is unreadable (EXR)")
            if depth.ndim == 3:
                depth = depth[:, :, 0]
        else:
            raise ItemError(f"depth {path.name}: unsupported format {suffix}")
    except ItemError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise ItemError(f"depth {path.name} is unreadable ({exc})") from None
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ItemError(f"depth {path.name} must be a 2-D map, got shape {depth.shape}")
    if size is not None and (depth.shape[1], depth.shape[0]) != tuple(size):
        raise ItemError(f"depth {path.name} is {depth.shape[1]}x{depth.shape[0]}, view is {size[0]}x{size[1]}")
    bad = ~np.isfinite(depth) | (depth < 0)
    if invalid_above is not None:
        bad |= depth >= invalid_above
    depth[bad] = 0.0
    return depth
