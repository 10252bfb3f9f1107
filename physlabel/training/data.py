"""Streaming training data from the pipeline's Parquet shards (layout: docs/shards.md).

The unit of work is one (file, row group): units are shuffled per epoch and dealt out to
DDP ranks and DataLoader workers (`get_worker_info`), each worker reads one row group at a
time and shuffles rows through a bounded buffer — memory does not grow with the dataset.
Dense maps come from `physlabel.shards.decode_row` (palette decoding lives there only).

A sample: image [3, S, S] float32 in [0, 1] (centre square crop resized to S), target
[4, S, S] normalised (friction, hardness, log10 E, log10 rho; NaN = invalid), fg [S, S]
bool, log_mass (ln kg, NaN = none), key "object_id/view".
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


def resolve_shard_dir(path: str | Path) -> Path:
    """Accept WS, WS/shards or WS/shards/data; return the folder holding the .parquet files."""
    p = Path(path)
    for cand in (p, p / "data", p / "shards" / "data"):
        if cand.is_dir() and any(cand.glob("*.parquet")):
            return cand
    raise UserError(f"no .parquet shards under {p} (expected WS/shards/data/{{split}}-*.parquet)")


def split_files(data_dir: Path, split: str) -> list[Path]:
    return shards.checked_shards(shards.shard_files(data_dir, split))


def count_rows(files: list[Path]) -> int:
    """Rows in the files, from Parquet metadata only."""
    return sum(shards.open_shard(f).metadata.num_rows for f in files)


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
                 world_size: int = 1) -> None:
        super().__init__()
        if crop % 14:
            raise UserError(f"--crop {crop} must be a multiple of the 14-pixel patch size (e.g. 518, 224, 56)")
        self.crop, self.norm, self.split = crop, dict(norm), split
        self.shuffle, self.shuffle_buffer, self.seed = shuffle, shuffle_buffer, seed
        self.rank, self.world_size = rank, world_size
        self.epoch = 0
        self.units = [(str(f), rg) for f in files for rg in range(shards.open_shard(f).metadata.num_row_groups)]
        self.num_rows = count_rows(files)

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

    def _rows(self) -> Iterator[dict[str, Any]]:
        for path, rg in self._my_units():
            pf = shards.open_shard(path)
            cols = [c for c in COLUMNS if c in pf.schema_arrow.names]
            for row in pf.read_row_group(rg, columns=cols).to_pylist():
                if self.split is None or row.get("split", self.split) == self.split:
                    yield row

    def _sample(self, row: dict[str, Any]) -> dict[str, Any]:
        sample = preprocess(shards.decode_row(row), crop=self.crop, norm=self.norm, mass_kg=row.get("mass_kg"))
        sample["key"] = f"{row['object_id']}/{row['view']}"
        return sample

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        rng = random.Random(hash((self.seed, self.epoch, self.rank, info.id if info else 0)))
        if not self.shuffle:
            for row in self._rows():
                yield self._sample(row)
            return
        buf: list[dict[str, Any]] = []
        for row in self._rows():
            buf.append(row)
            if len(buf) >= self.shuffle_buffer:
                yield self._sample(buf.pop(rng.randrange(len(buf))))
        rng.shuffle(buf)
        for row in buf:
            yield self._sample(row)


def make_loader(dataset: ShardStream, *, batch_size: int, num_workers: int, drop_last: bool) -> torch.utils.data.DataLoader:
    """DataLoader over a stream; more workers than units would only idle, so cap them."""
    workers = max(0, min(num_workers, len(dataset.units) // max(1, dataset.world_size)))
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=workers, drop_last=drop_last,
                                       pin_memory=torch.cuda.is_available(), persistent_workers=False)
