"""`physlabel eval`: a trained model against shard labels and sparse real measurements.

Dense: ADE, ALDE, APE and MnRE (physlabel.metrics) per property over every valid
foreground pixel of the split, pooled ("pixels"), and as the mean of per-object means
("objects", VoMP's aggregation); mass per object from the mean of its views' predictions.
Sparse (`--points`): measurements at pixel positions of images, NeRF2Physics style.

Preprocessing is the predictor's (`crop` by default, as training): only labelled pixels
the model sees are scored. `mass_table` lays the mass result out as the PhysVGGT report's
Table "Mass estimation on ABO-500", beside the rows published there.

Points file (CSV with a header; paths relative to the file):
    image,x,y,property,value,scale
    mug.png,120,88,friction,0.42,
    mug.png,130,60,shore,55,D
`property` is friction or shore; shore values are readings 0-100 on `scale` (A or D) and
are scored on the 0-200 axis; (x, y) are pixel coordinates of the original image.
A row that is not a usable point (not a number, NaN or infinite, a reading outside 0-100,
an unknown property) is listed under `skipped` with its line, like a point outside the image.
"""
from __future__ import annotations

import collections
import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from physlabel import holdout
from physlabel.errors import ItemError, UserError
from physlabel.fsutil import safe_join
from physlabel.imageio import load_image
from physlabel.metrics import MetricAccumulator
from physlabel.physics import hardness_axis
from physlabel.predict import MAP_NAMES, Predictor
from physlabel.shards import decode_row, iter_rows, open_shard, shard_files


def evaluate_shards(predictor: Predictor, shards_dir: str | Path, split: str = "test", *, batch_size: int = 8,
                    progress: bool = True) -> dict[str, Any]:
    from tqdm import tqdm
    from physlabel.training.data import resolve_shard_dir

    files = shard_files(resolve_shard_dir(shards_dir), split)
    if not files:
        raise UserError(f"no {split} shards under {shards_dir}")
    for path in files:  # a damaged footer stops eval, naming the file, before any prediction
        open_shard(path)
    pixels = {k: MetricAccumulator() for k in MAP_NAMES}
    per_object: dict[str, dict[str, MetricAccumulator]] = collections.defaultdict(lambda: {k: MetricAccumulator() for k in MAP_NAMES})
    masses: dict[str, list[float]] = collections.defaultdict(list)
    true_mass: dict[str, float] = {}
    views = clamped = 0
    failed: list[dict[str, str]] = []
    batch: list[dict[str, Any]] = []

    def flush():
        nonlocal views, clamped
        rows, decoded = [], []
        for row in batch:  # a row whose image or labels cannot be decoded fails alone
            try:
                decoded.append(decode_row(row))
                rows.append(row)
            except Exception as exc:
                failed.append({"object_id": str(row.get("object_id")), "view": str(row.get("view")),
                               "reason": f"cannot decode the row ({exc})"})
        preds = predictor.predict([d["image"] for d in decoded], [d["mask"] for d in decoded]) if decoded else []
        for row, d, p in zip(rows, decoded, preds):
            valid = d["valid"] & p.mask  # labelled pixels the model saw (inside the crop)
            for k in MAP_NAMES:
                pixels[k].add(p.maps[k][valid], d[k][valid])
                per_object[row["object_id"]][k].add(p.maps[k][valid], d[k][valid])
            masses[row["object_id"]].append(p.mass_kg)
            clamped += bool(p.out_of_range.get("mass", {}).get("clamped"))
            if row.get("mass_kg"):
                true_mass[row["object_id"]] = row["mass_kg"]
            views += 1
        batch.clear()

    bar = tqdm(desc=f"eval {split}", unit="view", disable=not progress)
    for row in iter_rows(files):
        batch.append(row)
        if len(batch) >= batch_size:
            flush()
            bar.update(batch_size)
    if batch:
        n = len(batch)
        flush()
        bar.update(n)
    bar.close()
    object_means = {}
    for k in MAP_NAMES:
        results = [acc[k].result() for acc in per_object.values() if acc[k].n]
        object_means[k] = {m: _mean([r[m] for r in results]) for m in ("ADE", "ALDE", "APE", "MnRE")}
        object_means[k]["objects"] = len(results)
    mass = MetricAccumulator()
    for obj, preds in masses.items():
        if obj in true_mass:
            mass.add([float(np.mean(preds))], [true_mass[obj]])
    held = holdout.items_in_shards(files)
    evaluated = {holdout.item_id(o) for o in masses}
    return {"split": split, "views": views, "objects": len(masses), "failed": failed,
            "pixels": {k: a.result() for k, a in pixels.items()}, "objects_mean": object_means,
            "mass": mass.result(), "mass_clamped_views": clamped,
            "preprocess": {"mode": predictor.preprocess, "scored": "labelled foreground pixels the model sees"
                           + (" (inside the centre square crop)" if predictor.preprocess == "crop" else "")},
            "abo500_test": bool(held) and evaluated == held,
            "aggregation": {"pixels": "plain mean over all valid foreground pixels of the split",
                            "objects_mean": "mean over objects of per-object pixel means",
                            "mass": "per object: mean of its views' predicted masses, then mean over objects"},
            "units": {"friction": "1", "shore": "0-200 axis", "youngs_modulus": "Pa", "density": "kg/m^3", "mass": "kg"}}


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


POINT_COLUMNS = ("image", "x", "y", "property", "value")


def read_points(path: str | Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The points of a measurements file, and its rows that are not usable points, each as
    {"line", "reason"} (reported with the points skipped later, never dropped unsaid). A file
    that cannot be read as CSV at all, or lacks a column, is one UserError."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            columns = reader.fieldnames or []
    except OSError as exc:
        raise UserError(f"points file {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise UserError(f"points file {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except csv.Error as exc:
        raise UserError(f"points file {path}: not a readable CSV ({exc})") from None
    missing = [c for c in POINT_COLUMNS if c not in columns]
    if missing:
        raise UserError(f"points file {path}: no {', '.join(missing)} column (the header needs "
                        f"{','.join(POINT_COLUMNS)},scale)")
    points, bad = [], []
    for line, row in enumerate(rows, 2):
        try:
            points.append({**_read_point(path, row), "line": line})
        except (ValueError, TypeError, ItemError) as exc:
            bad.append({"line": line, "reason": str(exc)})
    return points, bad


def _read_point(path: Path, row: dict[str, Any]) -> dict[str, Any]:
    """One CSV row as a point; ValueError (or ItemError for the image path) saying what is wrong."""
    prop = (row["property"] or "").strip()
    value = _finite(row["value"], "value")
    if prop == "shore":
        scale = (row.get("scale") or "").strip() or "A"
        if not 0 <= value <= 100:  # readings on one scale; the 0-200 axis is ours, not the file's
            raise ValueError(f"Shore reading {value:g} is not in 0-100")
        value = float(hardness_axis(value, scale))
    elif prop != "friction":
        raise ValueError(f"property {prop!r} is not friction or shore")
    image = safe_join(path.parent, (row["image"] or "").strip())
    # floor, not int(): x = -0.5 lies left of pixel 0, not in it
    return {"image": image, "x": math.floor(_finite(row["x"], "x")), "y": math.floor(_finite(row["y"], "y")),
            "property": prop, "value": value}


def _finite(text: Any, column: str) -> float:
    """A number from a CSV cell; NaN and infinity are not measurements (NaN would be scored as
    nothing, and int(inf) overflows)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{column} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{column} {text.strip()} is not a finite number")
    return value


def evaluate_points(predictor: Predictor, points_file: str | Path) -> dict[str, Any]:
    points, skipped = read_points(points_file)
    rows = len(points) + len(skipped)
    acc = {"friction": MetricAccumulator(), "shore": MetricAccumulator()}
    by_image: dict[Path, list[dict]] = collections.defaultdict(list)
    for p in points:
        by_image[p["image"]].append(p)
    for image, pts in by_image.items():
        try:
            img = load_image(image)
        except ItemError as exc:
            skipped += [{"line": p["line"], "reason": str(exc)} for p in pts]
            continue
        # score every measured pixel, also ones the foreground estimate missed
        pred = predictor.predict([img.rgb], [np.ones(img.rgb.shape[:2], bool)])[0]
        h, w = img.rgb.shape[:2]
        for p in pts:
            if not (0 <= p["x"] < w and 0 <= p["y"] < h):
                skipped.append({"line": p["line"], "reason": f"({p['x']}, {p['y']}) lies outside the {w}x{h} image"})
                continue
            if not pred.mask[p["y"], p["x"]]:
                skipped.append({"line": p["line"], "reason": f"({p['x']}, {p['y']}) lies outside the centre crop the "
                                                             "model sees (--preprocess pad predicts the whole image)"})
                continue
            acc[p["property"]].add([pred.maps[p["property"]][p["y"], p["x"]]], [p["value"]])
    return {"points": rows, "skipped": sorted(skipped, key=lambda s: s["line"]),
            **{k: a.result() for k, a in acc.items()},
            "aggregation": "plain mean over measured points; shore on the 0-200 axis"}


# The PhysVGGT technical report (Paul et al.), Table "Mass estimation on ABO-500" (100 test
# objects), as published: method, ADE (kg), ALDE, MnRE, paradigm.
# Its baselines are quoted there from the VoMP protocol and the respective papers; rows
# marked * the report took from existing work for reference.
REPORT_MASS_ROWS = [
    ("NeRF2Physics", 12.73, 0.736, 0.564, "per-scene NeRF + VLM"),
    ("PUGS", 9.46, 0.661, 0.576, "per-scene 3DGS"),
    ("Phys4DGen*", 9.96, 0.664, 0.566, "3DGS + MLLM"),
    ("VoMP", 8.43, 0.631, 0.576, "feed-forward"),
    ("PGVME", 8.32, 0.998, None, "feed-forward"),
    ("AURA", 8.33, 0.582, 0.634, "feed-forward + VLM"),
    ("PhysGS*", 8.25, 0.999, 0.474, "per-scene 3DGS + VLM"),
    ("GaussianProperty", 5.96, 0.744, 0.559, "3DGS + MLLM"),
    ("PhysVGGT (report)", 4.73, 0.574, 0.655, "feed-forward"),
]
REPORT_MASS_SOURCE = ("Paul et al., PhysVGGT: Feed-Forward Dense Physical Property Estimation from A Single Image "
                      "(technical report), Table 'Mass estimation on ABO-500' (100 test objects)")


def mass_table(dense: dict[str, Any], name: str = "this model") -> str:
    """The mass result in the report's layout, with the report's published rows above it."""
    m = dense["mass"]
    fmt = lambda v, d: "-" if v is None else f"{v:.{d}f}"
    where = ("the ABO-500 test split" if dense.get("abo500_test") else
             f"the {dense['split']} split of these shards, NOT the ABO-500 test split: the published rows are not comparable")
    lines = [f"Mass ({m['n']} objects; published rows: ABO-500 test, 100 objects; this model: {where})", "",
             "| Method | ADE (kg) ↓ | ALDE ↓ | MnRE ↑ | Paradigm |", "|---|---|---|---|---|"]
    lines += [f"| {r[0]} | {fmt(r[1], 2)} | {fmt(r[2], 3)} | {fmt(r[3], 3)} | {r[4]} |" for r in REPORT_MASS_ROWS]
    lines.append(f"| **{name}** | {fmt(m['ADE'], 2)} | {fmt(m['ALDE'], 3)} | {fmt(m['MnRE'], 3)} | feed-forward |")
    lines += ["", f"Published rows: {REPORT_MASS_SOURCE}."]
    return "\n".join(lines) + "\n"


def mass_table_json(dense: dict[str, Any]) -> dict[str, Any]:
    return {"source": REPORT_MASS_SOURCE, "abo500_test": dense.get("abo500_test", False),
            "published": [dict(zip(("method", "ADE_kg", "ALDE", "MnRE", "paradigm"), r)) for r in REPORT_MASS_ROWS],
            "this_model": {"ADE_kg": dense["mass"]["ADE"], "ALDE": dense["mass"]["ALDE"], "MnRE": dense["mass"]["MnRE"],
                           "objects": dense["mass"]["n"]}}


def markdown_table(report: dict[str, Any]) -> str:
    lines = ["| property | aggregation | ADE | ALDE | APE | MnRE | n |", "|---|---|---|---|---|---|---|"]
    fmt = lambda v: "-" if v is None else f"{v:.4g}"
    dense = report.get("dense")
    if dense:
        for k in MAP_NAMES:
            p, o = dense["pixels"][k], dense["objects_mean"][k]
            lines.append(f"| {k} | pixels | {fmt(p['ADE'])} | {fmt(p['ALDE'])} | {fmt(p['APE'])} | {fmt(p['MnRE'])} | {p['n']} |")
            lines.append(f"| {k} | objects | {fmt(o['ADE'])} | {fmt(o['ALDE'])} | {fmt(o['APE'])} | {fmt(o['MnRE'])} | {o['objects']} |")
        m = dense["mass"]
        lines.append(f"| mass (kg) | objects | {fmt(m['ADE'])} | {fmt(m['ALDE'])} | {fmt(m['APE'])} | {fmt(m['MnRE'])} | {m['n']} |")
    pts = report.get("points")
    if pts:
        for k in ("friction", "shore"):
            r = pts[k]
            lines.append(f"| {k} | points | {fmt(r['ADE'])} | {fmt(r['ALDE'])} | {fmt(r['APE'])} | {fmt(r['MnRE'])} | {r['n']} |")
    return "\n".join(lines) + "\n"
