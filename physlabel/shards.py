"""Training shards: Hugging Face-compatible Parquet files, one row per view.

Property maps are piecewise constant (one value per labelled part), so a view stores them
as a palette: a PNG of palette indices (`label_index`) plus one list per property with a
value per index. That is lossless, about 1000x smaller than dense float32 maps, and fast
to write. `decode_row` turns a row back into dense H x W arrays. Layout: docs/shards.md.
"""
from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from physlabel.errors import UserError
from physlabel.fsutil import atomic_path
from physlabel.imageio import write_label_png

SPLITS = ("train", "validation", "test")
# Float properties per palette entry, with their unit (written to the dataset card).
PROPERTIES = {
    "friction": "kinetic friction coefficient (dimensionless)",
    "shore": "Shore hardness on the 0-200 axis (A: 0-100, D: 100-200)",
    "youngs_modulus": "Young's modulus E, Pa",
    "density": "density rho, kg/m^3",
    "poisson": "Poisson's ratio nu (clamped to <= 0.49)",
    "lame_lambda": "Lame's first parameter lambda, Pa",
    "shear_modulus": "shear modulus (Lame mu), Pa",
    "bulk_modulus": "bulk modulus K, Pa",
}
_IMAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])

SCHEMA_FIELDS = [
    ("image", _IMAGE, {"_type": "Image"}),
    ("object_id", pa.string(), None),
    ("view", pa.string(), None),
    ("split", pa.string(), None),
    ("width", pa.int32(), None),
    ("height", pa.int32(), None),
    ("label_index", _IMAGE, {"_type": "Image"}),
    ("part_id", pa.list_(pa.int32()), None),
    ("material_id", pa.list_(pa.int32()), None),
    ("material", pa.list_(pa.string()), None),
    ("label_source", pa.list_(pa.string()), None),
    *[(name, pa.list_(pa.float32()), None) for name in PROPERTIES],
    ("shore_scale", pa.list_(pa.string()), None),
    ("K", pa.list_(pa.float64()), None),
    ("c2w", pa.list_(pa.float64()), None),
    ("mass_kg", pa.float64(), None),
]
# Optional (rasterize --color-column): the labels rendered in material colours, so a dataset
# viewer shows something legible instead of the near-black index PNG. Off by default: one
# more PNG encode per view.
COLOR_FIELD = ("label_color", _IMAGE, {"_type": "Image"})

# What every column holds, for the dataset card (docs/shards.md has the same table).
COLUMNS = {
    "image": "the view's original encoded image (PNG or JPEG)",
    "object_id": "object identifier", "view": "view name within the object", "split": "train, validation or test",
    "width": "image width, pixels", "height": "image height, pixels",
    "label_index": "PNG of palette indices (uint8, or uint16 above 255 entries); 0 = background",
    "label_color": "the labels rendered as RGB: each part in its material's colour, unlabelled foreground grey, "
                   "background black (only with `rasterize --color-column`)",
    "part_id": "per palette entry: the part id in the segmentation (-1 = background or unassigned)",
    "material_id": "per entry: material id in the table below (-1 = no label)",
    "material": "per entry: material name (null = no label)",
    "label_source": "per entry: where the label came from (see Label sources; null = no label)",
    **{name: f"per entry: {unit}" for name, unit in PROPERTIES.items()},
    "shore_scale": "per entry: `A` or `D`",
    "K": "3x3 intrinsics, row-major (9 values), or null",
    "c2w": "4x4 camera-to-world pose, row-major (16 values), OpenCV axes, metres, or null",
    "mass_kg": "object mass in kg, or null",
}
LABEL_SOURCE_MEANING = {
    "refined": "the cross-view vote after the composite correction (physlabel refine)",
    "raw": "an accepted answer of the vision-language model for this view's part (physlabel query)",
    "human": "a person's correction on the review page (physlabel review), winning over the model's labels",
    "gt": "the source's ground truth",
}
# Material colours (by material id, repeating past the list): distinct, readable on black and white.
MATERIAL_COLOURS = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178), (213, 94, 0),
                    (204, 121, 167), (153, 102, 51), (128, 0, 128), (170, 255, 195), (255, 80, 80), (180, 180, 60),
                    (0, 200, 200), (255, 160, 200), (120, 120, 255), (90, 160, 40)]
UNLABELLED_RGB = (110, 110, 110)


def material_rgb(material_id: int) -> tuple[int, int, int]:
    return MATERIAL_COLOURS[material_id % len(MATERIAL_COLOURS)] if material_id >= 0 else UNLABELLED_RGB


def color_png(index: np.ndarray, palette: Sequence["PaletteEntry"]) -> bytes:
    """RGB PNG of one view's labels in material colours (background black)."""
    lut = np.array([(0, 0, 0)] + [material_rgb(e.material_id) for e in palette[1:]], np.uint8)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(lut[index], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("label colour encoding failed")
    return buf.tobytes()


def _hf_feature(arrow_type: pa.DataType, override: dict | None) -> dict:
    if override is not None:
        return override
    if pa.types.is_list(arrow_type):
        return {"feature": _hf_feature(arrow_type.value_type, None), "_type": "Sequence"}
    names = {pa.string(): "string", pa.int32(): "int32", pa.float32(): "float32", pa.float64(): "float64"}
    return {"dtype": names[arrow_type], "_type": "Value"}


def schema_fields(color: bool = False) -> list[tuple]:
    """The columns, with the colour-rendered labels after `label_index` when asked."""
    if not color:
        return SCHEMA_FIELDS
    at = [name for name, _, _ in SCHEMA_FIELDS].index("label_index") + 1
    return [*SCHEMA_FIELDS[:at], COLOR_FIELD, *SCHEMA_FIELDS[at:]]


def arrow_schema(color: bool = False) -> pa.Schema:
    """The shard schema, with the `huggingface` metadata that makes `datasets` decode images."""
    fields = schema_fields(color)
    features = {name: _hf_feature(t, hf) for name, t, hf in fields}
    meta = {"huggingface": json.dumps({"info": {"features": features}})}
    return pa.schema([pa.field(name, t) for name, t, _ in fields], metadata=meta)


@dataclass
class PaletteEntry:
    """Values shared by every pixel of one palette index. None/NaN = no accepted label."""

    part_id: int = -1
    material_id: int = -1
    material: str | None = None
    label_source: str | None = None
    shore_scale: str | None = None
    values: dict[str, float] | None = None  # PROPERTIES -> value; None = invalid


def make_row(*, object_id: str, view: str, split: str, image_bytes: bytes, image_name: str,
             index: np.ndarray, palette: Sequence[PaletteEntry], K: np.ndarray | None = None,
             c2w: np.ndarray | None = None, mass_kg: float | None = None, color: bool = False,
             index_png: bytes | None = None) -> dict[str, Any]:
    """One shard row. `index` is H x W of palette indices, 0 = background; `color` adds
    `label_color` (the labels in material colours); `index_png`: the index map already
    encoded (a PNG that decodes to `index`), else write_label_png encodes it."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, not {split!r}")
    h, w = index.shape
    row: dict[str, Any] = {
        "image": {"bytes": image_bytes, "path": image_name},
        "object_id": object_id, "view": view, "split": split, "width": w, "height": h,
        "label_index": {"bytes": write_label_png(index) if index_png is None else index_png,
                        "path": f"{object_id}/{view}_index.png"},
        "part_id": [e.part_id for e in palette],
        "material_id": [e.material_id for e in palette],
        "material": [e.material for e in palette],
        "label_source": [e.label_source for e in palette],
        "shore_scale": [e.shore_scale for e in palette],
        "K": None if K is None else [float(v) for v in np.asarray(K).ravel()],
        "c2w": None if c2w is None else [float(v) for v in np.asarray(c2w).ravel()],
        "mass_kg": None if mass_kg is None or not math.isfinite(mass_kg) else float(mass_kg),
    }
    for name in PROPERTIES:
        row[name] = [math.nan if e.values is None else float(e.values[name]) for e in palette]
    if color:
        row["label_color"] = {"bytes": color_png(index, palette), "path": f"{object_id}/{view}_color.png"}
    return row


def write_shard(path: str | Path, rows: Iterable[dict[str, Any]], *, row_group_size: int = 128,
                extra_metadata: dict[str, str] | None = None, color: bool = False) -> int:
    """Write rows to one Parquet file atomically (temp name, then rename). Returns the row count.

    Rows are written a row group at a time, so memory is bounded by `row_group_size`.
    `color`: the rows carry `label_color` (make_row(color=True)).
    """
    schema = arrow_schema(color)
    if extra_metadata:
        schema = schema.with_metadata({**schema.metadata, **{k.encode(): v.encode() for k, v in extra_metadata.items()}})
    count = 0
    with atomic_path(path) as tmp:
        # Media bytes are already compressed (PNG/JPEG): storing them as they are is faster
        # and is the Hugging Face convention; zstd still shrinks the palette lists.
        compression = {name: "none" if hf == {"_type": "Image"} else "zstd" for name, _, hf in schema_fields(color)}
        # Page checksums: a flipped bit anywhere in the data is found on reading (open_shard),
        # not decoded into a wrong image or label.
        with pq.ParquetWriter(tmp, schema, compression=compression, use_dictionary=False,
                              write_page_checksum=True) as writer:
            batch: list[dict[str, Any]] = []
            for row in rows:
                batch.append(row)
                if len(batch) >= row_group_size:
                    writer.write_table(pa.Table.from_pylist(batch, schema=schema))
                    count += len(batch)
                    batch = []
            if batch or count == 0:
                writer.write_table(pa.Table.from_pylist(batch, schema=schema))
                count += len(batch)
    return count


def shard_name(split: str, index: int, total: int) -> str:
    return f"{split}-{index:05d}-of-{total:05d}.parquet"


def shard_files(data_dir: str | Path, split: str | None = None) -> list[Path]:
    pattern = f"{split}-*.parquet" if split else "*.parquet"
    return sorted(Path(data_dir).glob(pattern))


_READ_ERRORS = (pa.ArrowException, OSError, ValueError, EOFError)


class ShardError(UserError):
    """A shard that cannot be read. Raised in a DataLoader worker, torch re-raises it in the
    main process as ShardError(<the worker's traceback>): keep only the original line."""

    def __init__(self, message: str):
        if "Traceback (most recent call last)" in message:
            message = message.rstrip().splitlines()[-1].split(": ", 1)[-1]
        super().__init__(message)


def _corrupt_shard(path: str | Path, exc: BaseException) -> ShardError:
    first = (str(exc).splitlines() or [type(exc).__name__])[0][:160]
    return ShardError(f"shard {path} is corrupt or not a Parquet file ({first}); rerun "
                     "`physlabel rasterize WS --force` to write it again, or remove it")


class Shard(pq.ParquetFile):
    """A shard file whose read errors stop the command with one line naming the file."""

    def __init__(self, path: str | Path):
        self.shard_path = Path(path)
        super().__init__(path, page_checksum_verification=True)

    def read_row_group(self, *args, **kwargs):
        try:
            return super().read_row_group(*args, **kwargs)
        except _READ_ERRORS as exc:
            raise _corrupt_shard(self.shard_path, exc) from None

    def iter_batches(self, *args, **kwargs):
        try:
            yield from super().iter_batches(*args, **kwargs)
        except _READ_ERRORS as exc:
            raise _corrupt_shard(self.shard_path, exc) from None


def open_shard(path: str | Path) -> Shard:
    """A shard opened for reading, its footer and schema checked: an empty, truncated or
    footer-less file raises ShardError (a UserError) naming it; so do damaged pages when
    they are read (training and eval read shards through this)."""
    try:
        shard = Shard(path)
        shard.schema_arrow  # decodes the footer's schema
    except _READ_ERRORS as exc:
        raise _corrupt_shard(path, exc) from None
    return shard


def checked_shards(files: Iterable[str | Path], columns: Iterable[str] = ()) -> list[Path]:
    """The files, each opened once so that one with a damaged footer, or without one of
    `columns`, stops the command (ShardError naming it) before any work starts."""
    files = [Path(p) for p in files]
    needed = list(columns)
    for path in files:
        names = set(open_shard(path).schema_arrow.names)
        missing = [c for c in needed if c not in names]
        if missing:
            raise ShardError(f"shard {path} has no column {', '.join(missing)}: not one `physlabel rasterize` "
                             "wrote, or cut down since")
    return files


def iter_rows(paths: Iterable[str | Path], columns: list[str] | None = None,
              batch_size: int = 32) -> Iterator[dict[str, Any]]:
    """Stream rows from shard files (bounded memory: one batch at a time)."""
    for path in paths:
        for batch in open_shard(path).iter_batches(batch_size=batch_size, columns=columns):
            yield from batch.to_pylist()


def _media_bytes(value: Any) -> bytes:
    """Bytes of an Image cell from pyarrow ({"bytes", "path"}) or datasets (a PIL image)."""
    if isinstance(value, dict):
        return value["bytes"]
    if hasattr(value, "save"):  # PIL image, as `datasets` decodes it
        buf = io.BytesIO()
        value.save(buf, format="PNG")
        return buf.getvalue()
    raise TypeError(f"not an image cell: {type(value).__name__}")


def decode_index(value: Any) -> np.ndarray:
    if hasattr(value, "save") and not isinstance(value, dict):
        return np.asarray(value).astype(np.int64)
    data = np.frombuffer(_media_bytes(value), np.uint8)
    index = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if index is None:
        raise ValueError("label_index is not a readable PNG")
    return index.astype(np.int64)


def decode_image(value: Any) -> np.ndarray:
    """H x W x 3 uint8 RGB of the row's image (alpha dropped)."""
    if hasattr(value, "convert") and not isinstance(value, dict):
        return np.asarray(value.convert("RGB"))
    img = cv2.imdecode(np.frombuffer(_media_bytes(value), np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("image is not decodable")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_row(row: dict[str, Any], *, with_image: bool = True) -> dict[str, np.ndarray]:
    """Dense maps of one row: every property as float32 H x W (NaN = invalid), plus
    `mask` (foreground, bool), `valid` (labelled foreground, bool), `part_id` and
    `material_id` (int32, -1 = none), and `image` (H x W x 3 uint8) when asked."""
    index = decode_index(row["label_index"])
    out: dict[str, np.ndarray] = {}
    for name in PROPERTIES:
        out[name] = np.asarray(row[name], dtype=np.float32)[index]
    out["part_id"] = np.asarray(row["part_id"], dtype=np.int32)[index]
    out["material_id"] = np.asarray(row["material_id"], dtype=np.int32)[index]
    out["mask"] = index > 0
    out["valid"] = out["mask"] & np.isfinite(out["friction"])
    if with_image:
        out["image"] = decode_image(row["image"])
    return out


TASK_CATEGORIES = ("image-segmentation", "image-to-image")
TAGS = ("physical-properties", "friction", "shore-hardness", "youngs-modulus", "density", "mass",
        "pseudo-labels", "multi-view", "physlabel")


def label_source_counts(data_dir: str | Path) -> dict[str, int]:
    """Palette entries (labelled parts over all views) per label source in the shards."""
    counts: dict[str, int] = {}
    for path in shard_files(data_dir):
        for entries in pq.read_table(path, columns=["label_source"]).column("label_source").to_pylist():
            for source in entries:
                if source is not None:
                    counts[source] = counts.get(source, 0) + 1
    return dict(sorted(counts.items()))


def write_dataset_card(shards_dir: str | Path, *, counts: dict[str, dict[str, int]],
                       materials: list[dict[str, Any]], source: str, license: str | None = None,
                       color: bool = False, labels: str = "auto") -> None:
    """README.md (dataset card) and dataset_info.json beside data/. `source` names the
    workspace (a name, never a local path: the card is meant to be published)."""
    from physlabel.fsutil import atomic_write_text

    shards_dir = Path(shards_dir)
    used = label_source_counts(shards_dir / "data")
    fields = schema_fields(color)
    info = {
        "description": "physlabel pseudo-label shards: one row per view, palette-encoded property maps",
        "source": source,
        "license": license,
        "task_categories": list(TASK_CATEGORIES),
        "tags": list(TAGS),
        "columns": {name: COLUMNS[name] for name, _, _ in fields},
        "features": json.loads(arrow_schema(color).metadata[b"huggingface"])["info"]["features"],
        "units": PROPERTIES,
        "encoding": "label_index PNG of palette indices (0 = background); property lists hold one value per index; NaN = no accepted label",
        "label_sources": {"setting": labels, "meaning": LABEL_SOURCE_MEANING, "entries": used},
        "splits": counts,
        "materials": materials,
    }
    atomic_write_text(shards_dir / "dataset_info.json", json.dumps(info, indent=2) + "\n")
    licence_text = (f"License: `{license}` (set with `physlabel rasterize --license`)." if license else
                    "License: **not set**. No license was given when these shards were written; set one with "
                    "`physlabel rasterize WS --license ID` (an SPDX id such as `cc-by-4.0`, or `other`) after "
                    "checking the terms of the source images.")
    lines = [
        "---",
        *([f"license: {license}"] if license else []),
        "pretty_name: physlabel physical-property pseudo-labels",
        "task_categories:", *[f"- {t}" for t in TASK_CATEGORIES],
        "tags:", *[f"- {t}" for t in TAGS],
        "configs:",
        "- config_name: default",
        "  data_files:",
        *[f"  - split: {s}\n    path: data/{s}-*.parquet" for s in SPLITS if counts.get(s, {}).get("rows")],
        "---",
        "# physlabel pseudo-label shards",
        "",
        "Dense physical-property labels (friction, Shore hardness, Young's modulus, density, Poisson's",
        "ratio, Lame and bulk moduli, object mass) for multi-view object images, one row per view,",
        f"written by `physlabel rasterize` from the workspace `{source}`.",
        "",
        licence_text,
        "",
        "| split | objects | views | files |",
        "|---|---|---|---|",
        *[f"| {s} | {c.get('objects', 0)} | {c.get('rows', 0)} | {c.get('files', 0)} |" for s, c in counts.items()],
        "",
        "## Columns",
        "",
        "| column | meaning |",
        "|---|---|",
        *[f"| `{name}` | {COLUMNS[name]} |" for name, _, _ in fields],
        "",
        "## Label sources",
        "",
        f"Labels were taken with `--labels {labels}`; each palette entry's `label_source` says where its",
        "label came from:",
        "",
        "| label_source | meaning | entries |",
        "|---|---|---|",
        *[f"| `{k}` | {v} | {used.get(k, 0)} |" for k, v in LABEL_SOURCE_MEANING.items()],
        "",
        "## Encoding",
        "",
        "Maps are palette-encoded and lossless: `label_index` is a PNG (uint8, or uint16 above",
        "255 entries) of indices, 0 = background; each property column is a list with one value",
        "per index. A dense map is `np.asarray(row[prop], np.float32)[index]`; NaN marks",
        "foreground without an accepted label (invalid, never zero). `physlabel.shards.decode_row`",
        "does this for pyarrow and `datasets` rows.",
        "",
        "## Materials",
        "",
        "| id | material |",
        "|---|---|",
        *[f"| {m['id']} | {m['name']} |" for m in materials],
        "",
    ]
    atomic_write_text(shards_dir / "README.md", "\n".join(lines))
