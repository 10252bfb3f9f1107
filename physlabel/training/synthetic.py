"""Small synthetic shards for tests, benchmarks and smoke runs (written with physlabel.shards).

Each view: a noisy background and 1-3 parts (rectangles / ellipses), each of one of
`MATERIALS`; a part's colour and stripe texture identify its material, its property values
are the material's with a little per-object jitter, about 1 in 10 parts is unlabelled (NaN,
invalid), and mass follows density x part area. A model that learns colour -> material
beats the constant prediction; one that does not, does not. With `views` > 1 each object is
seen `views` times: the same parts, materials, values and mass, the parts moved by a few
pixels per view (for --views-per-sample).
"""
from __future__ import annotations

import zlib
from pathlib import Path

import cv2
import numpy as np

from physlabel import shards

# name: (RGB colour, friction, shore 0-200 axis, E Pa, density kg/m^3)
MATERIALS = {
    "wood": ((150, 100, 50), 0.25, 150.0, 1.1e10, 650.0),
    "steel": ((190, 190, 200), 0.42, 190.0, 2.0e11, 7850.0),
    "rubber": ((30, 30, 30), 0.75, 60.0, 3.0e6, 1100.0),
    "foam": ((240, 230, 80), 0.70, 20.0, 5.0e4, 30.0),
    "fabric": ((200, 40, 40), 0.30, 40.0, 1.0e8, 300.0),
    "glass": ((80, 160, 220), 0.40, 180.0, 6.9e10, 2500.0),
}


def _entry(name: str, rng: np.random.Generator, part: int, labelled: bool) -> shards.PaletteEntry:
    _, mu, shore, e, rho = MATERIALS[name]
    j = lambda: float(np.exp(rng.normal(0.0, 0.05)))  # noqa: E731 - 5 % multiplicative jitter
    values = None
    if labelled:
        nu = 0.3
        ee = e * j()
        values = {"friction": mu * j(), "shore": min(200.0, shore * j()), "youngs_modulus": ee, "density": rho * j(),
                  "poisson": nu, "lame_lambda": ee * nu / ((1 + nu) * (1 - 2 * nu)),
                  "shear_modulus": ee / (2 * (1 + nu)), "bulk_modulus": ee / (3 * (1 - 2 * nu))}
    return shards.PaletteEntry(part_id=part, material_id=list(MATERIALS).index(name) if labelled else -1,
                               material=name if labelled else None, label_source="gt" if labelled else None,
                               shore_scale=("D" if shore > 100 else "A") if labelled else None, values=values)


def synthetic_row(rng: np.random.Generator, *, object_id: str, view: str, split: str, size: int,
                  offset: tuple[int, int] = (0, 0)) -> dict:
    """One view; `offset` (dx, dy) moves every part (the object's mass stays that of the
    unmoved parts)."""
    img = rng.normal(60, 8, (size, size, 3)).clip(0, 255)
    index = np.zeros((size, size), np.int32)
    palette = [shards.PaletteEntry()]
    mass = 0.0
    names = list(MATERIALS)
    for k in range(int(rng.integers(1, 4))):
        name = names[int(rng.integers(len(names)))]
        labelled = rng.random() > 0.1
        cy, cx = rng.integers(size // 5, 4 * size // 5, 2)
        ry, rx = rng.integers(size // 8, size // 3, 2)
        rect = rng.random() < 0.5

        def draw(x: int, y: int) -> np.ndarray:
            mask = np.zeros((size, size), np.uint8)
            if rect:
                cv2.rectangle(mask, (int(x - rx), int(y - ry)), (int(x + rx), int(y + ry)), 1, -1)
            else:
                cv2.ellipse(mask, (int(x), int(y)), (int(rx), int(ry)), 0, 0, 360, 1, -1)
            return mask > 0
        m = draw(cx + offset[0], cy + offset[1])
        colour = np.array(MATERIALS[name][0], np.float64)
        stripes = 1.0 + 0.15 * np.sin(np.arange(size) * (0.5 + names.index(name) * 0.4))[None, :, None]
        img[m] = (colour * stripes + rng.normal(0, 6, (size, size, 3)))[m]
        index[m] = len(palette)
        palette.append(_entry(name, rng, k, labelled))
        mass += MATERIALS[name][4] * (draw(cx, cy) if any(offset) else m).mean() * 1e-3
    ok, png = cv2.imencode(".png", cv2.cvtColor(img.clip(0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    assert ok
    used = sorted(set(np.unique(index).tolist()))  # parts fully covered by later parts vanish
    remap = np.zeros(len(palette), np.int32)
    remap[used] = np.arange(len(used))
    return shards.make_row(object_id=object_id, view=view, split=split, image_bytes=png.tobytes(),
                           image_name=f"{object_id}/{view}.png", index=remap[index],
                           palette=[palette[i] for i in used], mass_kg=max(mass, 0.05) if rng.random() > 0.2 else None)


def _object_rows(rng: np.random.Generator, *, object_id: str, split: str, size: int, views: int, seed: int) -> list[dict]:
    """`views` views of one object: the object's draws are replayed per view, only the offset changes."""
    if views == 1:
        return [synthetic_row(rng, object_id=object_id, view="v0", split=split, size=size)]
    state = rng.bit_generator.state
    shift = np.random.default_rng([seed, zlib.crc32(object_id.encode())])   # offsets of this object's views
    rows = []
    for v in range(views):
        rng.bit_generator.state = state
        offset = (0, 0) if v == 0 else tuple(int(d) for d in shift.integers(-(size // 10), size // 10 + 1, 2))
        rows.append(synthetic_row(rng, object_id=object_id, view=f"v{v}", split=split, size=size, offset=offset))
    return rows


def write_synthetic_shards(data_dir: str | Path, *, train: int = 64, validation: int = 16, size: int = 64,
                           seed: int = 0, rows_per_file: int = 32, row_group_size: int = 8, views: int = 1) -> Path:
    """Write {split}-NNNNN-of-NNNNN.parquet files under data_dir; returns data_dir. `train` and
    `validation` count objects; each has `views` rows (views), contiguous in the files."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for split, n_objects in (("train", train), ("validation", validation)):
        rows = [row for i in range(n_objects)
                for row in _object_rows(rng, object_id=f"{split}{i:05d}", split=split, size=size, views=views, seed=seed)]
        per_file = max(1, rows_per_file // views) * views            # whole objects per file
        files = max(1, -(-len(rows) // per_file))
        for f in range(files):
            chunk = rows[f * per_file:(f + 1) * per_file]
            shards.write_shard(data_dir / shards.shard_name(split, f, files), chunk, row_group_size=row_group_size)
    return data_dir
