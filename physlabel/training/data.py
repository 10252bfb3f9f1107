"""Streaming training data from the pipeline's Parquet shards (layout: docs/shards.md).

The unit of work is one (file, row group): units are shuffled per epoch and dealt out to
DDP ranks and DataLoader workers (`get_worker_info`), each worker reads one row group at a
time and shuffles rows through a bounded buffer — memory does not grow with the dataset.
Dense maps come from `physlabel.shards.decode_row` (palette decoding lives there only).

A sample: image [3, S, S] float32 in [0, 1] (centre square crop resized to S), target
[4, S, S] normalised (friction, hardness, log10 E, log10 rho; NaN = invalid), fg [S, S]
bool, log_mass (ln kg, NaN = none), key "object_id/view".

With `views_per_sample` N > 1 a sample is one view set of an object: image [N, 3, S, S],
target [N, 4, S, S], fg [N, S, S], log_mass [N], key "object_id/v1+v2+...". An object's
views are dealt into sets once, by a shuffle seeded with (seed, object_id), never per epoch:
the same sets come back every epoch, so the feature cache (keyed by the set) holds about one
entry per image; the last set is topped up from the object's first views, and an object
with fewer than N views repeats views. Units are then row-group ranges that never split an
object (rows of one object are contiguous in the shards rasterize writes).
"""
from __future__ import annotations

import random
from pathlib import Path
from typing import Any, Iterator, Mapping

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from physlabel import shards
from physlabel.errors import UserError
from physlabel.training.normalise import log_mass, normalise_maps

# Columns decode_row needs plus identity and mass; K/c2w/material names are not read.
COLUMNS = ["image", "label_index", "object_id", "view", "split", "part_id", "material_id", "mass_kg",
           *shards.PROPERTIES]
REQUIRED_COLUMNS = [c for c in COLUMNS if c not in ("split", "mass_kg")]  # split and mass may be absent


def resolve_shard_dir(path: str | Path) -> Path:
    """Accept WS, WS/shards or WS/shards/data; return the folder holding the .parquet files."""
    p = Path(path)
    for cand in (p, p / "data", p / "shards" / "data"):
        if cand.is_dir() and any(cand.glob("*.parquet")):
            return cand
    raise UserError(f"no .parquet shards under {p} (expected WS/shards/data/{{split}}-*.parquet)")


def split_files(data_dir: Path, split: str) -> list[Path]:
    return shards.checked_shards(shards.shard_files(data_dir, split), REQUIRED_COLUMNS)


def count_rows(files: list[Path]) -> int:
    """Rows in the files, from Parquet metadata only."""
    return sum(shards.open_shard(f).metadata.num_rows for f in files)


def view_sets(object_id: str, views: list[str], n: int, seed: int) -> list[list[str]]:
    """The fixed view sets of one object: its views shuffled by (seed, object_id), in sets of n."""
    order = sorted(views)
    random.Random(f"{seed}:{object_id}").shuffle(order)
    sets = [order[i:i + n] for i in range(0, len(order), n)]
    if len(sets[-1]) < n:                                   # top up from the first views, cyclically
        start = len(order) - len(sets[-1])
        sets[-1] = [order[i % len(order)] for i in range(start, start + n)]
    return sets


def _object_units(files: list[Path], split: str | None) -> tuple[list[tuple[str, tuple[int, ...]]], dict[str, int]]:
    """Row-group ranges that never split an object, and the rows of each object in `split`;
    reads the object_id and split columns alone."""
    units: list[tuple[str, tuple[int, ...]]] = []
    counts: dict[str, int] = {}
    for f in files:
        pf = shards.open_shard(f)
        cols = [c for c in ("object_id", "split") if c in pf.schema_arrow.names]
        current: list[int] = []
        last = None
        for rg in range(pf.metadata.num_row_groups):
            table = pf.read_row_group(rg, columns=cols).to_pydict()
            ids = table["object_id"]
            if current and ids and ids[0] != last:
                units.append((str(f), tuple(current)))
                current = []
            current.append(rg)
            last = ids[-1] if ids else last
            for oid, sp in zip(ids, table.get("split", [split] * len(ids))):
                if split is None or sp == split:
                    counts[oid] = counts.get(oid, 0) + 1
        if current:
            units.append((str(f), tuple(current)))
    return units, counts


def _centre_square(a: np.ndarray) -> np.ndarray:
    h, w = a.shape[:2]
    s = min(h, w)
    y, x = (h - s) // 2, (w - s) // 2
    return a[y:y + s, x:x + s]


def preprocess(maps: Mapping[str, np.ndarray], *, crop: int, norm: Mapping[str, Any], mass_kg: float | None) -> dict[str, Any]:
    """decode_row output -> one training sample at crop x crop pixels (centre crop, then resize)."""
    img = _centre_square(maps["image"])
    img = cv2.resize(img, (crop, crop), interpolation=cv2.INTER_AREA if img.shape[0] > crop else cv2.INTER_LINEAR)
    target = normalise_maps(maps, norm)                                   # [4, H, W]
    # Nearest for labels: they are piecewise constant and NaN must not bleed into neighbours.
    target = np.stack([cv2.resize(_centre_square(t), (crop, crop), interpolation=cv2.INTER_NEAREST) for t in target])
    fg = cv2.resize(_centre_square(maps["mask"]).astype(np.uint8), (crop, crop), interpolation=cv2.INTER_NEAREST) > 0
    return {
        "image": torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0),
        "target": torch.from_numpy(target),
        "fg": torch.from_numpy(fg),
        "log_mass": torch.tensor(log_mass(mass_kg), dtype=torch.float32),
    }


class ShardStream(IterableDataset):
    """Iterates the rows of the given shard files once per epoch (see module docstring)."""

    def __init__(self, *, files: list[Path], crop: int, norm: Mapping[str, Any], split: str | None = None,
                 shuffle: bool = True, shuffle_buffer: int = 64, seed: int = 42, rank: int = 0,
                 world_size: int = 1, views_per_sample: int = 1) -> None:
        super().__init__()
        if crop % 14:
            raise UserError(f"--crop {crop} must be a multiple of the 14-pixel patch size (e.g. 518, 224, 56)")
        self.crop, self.norm, self.split = crop, dict(norm), split
        self.shuffle, self.shuffle_buffer, self.seed = shuffle, shuffle_buffer, seed
        self.rank, self.world_size = rank, world_size
        self.epoch = 0
        self.views = views_per_sample
        self.num_rows = count_rows(files)
        if self.views == 1:
            self.units = [(str(f), (rg,)) for f in files for rg in range(shards.open_shard(f).metadata.num_row_groups)]
            self.num_samples = self.num_rows
        else:
            self.units, counts = _object_units(files, split)
            self.num_samples = sum(-(-c // self.views) for c in counts.values())

    def set_epoch(self, epoch: int) -> None:
        """Workers are re-created each epoch and copy this, so the shuffle changes per epoch."""
        self.epoch = epoch

    def _my_units(self) -> list[tuple[str, int]]:
        units = list(self.units)
        if self.shuffle:
            random.Random(self.seed + self.epoch).shuffle(units)
        info = get_worker_info()
        nw, wid = (info.num_workers, info.id) if info else (1, 0)
        share, index = self.world_size * nw, self.rank * nw + wid
        return units[index::share]

    def _unit_rows(self, path: str, row_groups: tuple[int, ...]) -> Iterator[dict[str, Any]]:
        pf = shards.open_shard(path)
        cols = [c for c in COLUMNS if c in pf.schema_arrow.names]
        for rg in row_groups:
            for row in pf.read_row_group(rg, columns=cols).to_pylist():
                if self.split is None or row.get("split", self.split) == self.split:
                    yield row

    def _items(self) -> Iterator[list[dict[str, Any]]]:
        """The rows of each sample: [row], or one view set's rows."""
        for path, row_groups in self._my_units():
            if self.views == 1:
                yield from ([row] for row in self._unit_rows(path, row_groups))
                continue
            objects: dict[str, dict[str, dict[str, Any]]] = {}        # this unit's rows by object, view
            for row in self._unit_rows(path, row_groups):
                objects.setdefault(row["object_id"], {})[row["view"]] = row
            for oid, rows in objects.items():
                for names in view_sets(oid, list(rows), self.views, self.seed):
                    yield [rows[v] for v in names]

    def _sample(self, rows: list[dict[str, Any]]) -> dict[str, Any]:
        per_view = [preprocess(shards.decode_row(r), crop=self.crop, norm=self.norm, mass_kg=r.get("mass_kg"))
                    for r in rows]
        sample = per_view[0] if self.views == 1 else {k: torch.stack([v[k] for v in per_view]) for k in per_view[0]}
        sample["key"] = f"{rows[0]['object_id']}/{'+'.join(str(r['view']) for r in rows)}"
        return sample

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        rng = random.Random(hash((self.seed, self.epoch, self.rank, info.id if info else 0)))
        if not self.shuffle:
            for item in self._items():
                yield self._sample(item)
            return
        buf: list[list[dict[str, Any]]] = []
        size = max(1, self.shuffle_buffer // self.views)              # about shuffle_buffer rows held
        for item in self._items():
            buf.append(item)
            if len(buf) >= size:
                yield self._sample(buf.pop(rng.randrange(len(buf))))
        rng.shuffle(buf)
        for item in buf:
            yield self._sample(item)


def make_loader(dataset: ShardStream, *, batch_size: int, num_workers: int, drop_last: bool) -> torch.utils.data.DataLoader:
    """DataLoader over a stream; more workers than units would only idle, so cap them."""
    workers = max(0, min(num_workers, len(dataset.units) // max(1, dataset.world_size)))
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=workers, drop_last=drop_last,
                                       pin_memory=torch.cuda.is_available(), persistent_workers=False)
