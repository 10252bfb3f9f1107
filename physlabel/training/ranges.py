"""The range of every target in the training split, stored with each checkpoint.

The predictor flags predictions outside them and clamps the mass to its range: the mass
head regresses ln kg without bounds, so an image unlike the training data (a real photo
for a model trained on synthetic objects) can come out at millions of kilograms.
Read from the palette lists and the mass column only (no image is decoded).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from physlabel.shards import open_shard

# Dense targets as decode_row / the predictor name them, in physical units.
DENSE = ("friction", "shore", "youngs_modulus", "density")


def training_ranges(files: list[Path], split: str | None = None) -> dict[str, Any]:
    """{"friction": [lo, hi], ..., "mass_kg": [lo, hi] or None, "rows": n}; a property no
    row labels is None."""
    lo = {k: math.inf for k in (*DENSE, "mass_kg")}
    hi = {k: -math.inf for k in lo}
    rows = 0
    for path in files:
        pf = open_shard(path)  # a damaged file stops training, naming it
        columns = [c for c in (*DENSE, "mass_kg", "split") if c in pf.schema_arrow.names]
        for batch in pf.iter_batches(columns=columns, batch_size=1024):
            table = batch.to_pydict()
            keep = [split is None or s == split for s in table.get("split", [split] * batch.num_rows)]
            rows += sum(keep)
            for name in (*DENSE, "mass_kg"):
                if name not in table:
                    continue
                cells = [c for c, k in zip(table[name], keep) if k and c is not None]
                values = np.asarray([v for c in cells for v in (c if isinstance(c, list) else [c])], np.float64)
                values = values[np.isfinite(values) & ((values > 0) if name == "mass_kg" else True)]
                if values.size:
                    lo[name], hi[name] = min(lo[name], float(values.min())), max(hi[name], float(values.max()))
    out: dict[str, Any] = {k: ([lo[k], hi[k]] if lo[k] <= hi[k] else None) for k in lo}
    out["rows"] = rows
    return out
