"""`physlabel predict`: dense physical maps, mass and a grasp-force map from single images.

Any size and aspect. Preprocessing (`preprocess`): "crop" (default), as training does: the
centre square of the image, resized to the model's input side; the maps cover that square
and hold NaN outside it. "pad": the image padded to a square with its border colour, so the
whole image is predicted. Foreground comes from the alpha channel when there is one, else it
is estimated; an image whose estimate is empty fails with its reason. Predictions outside
the ranges of the training split (stored in the checkpoint) are flagged, and the mass is
clamped to its range. Per image the output folder gets `maps.npz` (physical units),
`panel.png`, and `summary.json` (mass, regions with the nearest material, the best contact
region and its grip force, preprocessing, flags).
"""
from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import atomic_path, atomic_write_bytes, atomic_write_json
from physlabel.imageio import load_image
from physlabel.material_table import MaterialTable, load_table
from physlabel.physics import hardness_axis

log = logging.getLogger(__name__)
G = 9.81  # m/s^2
MIN_REGION_SHARE = 0.02  # regions smaller than this share of the object are not reported
MAP_NAMES = ("friction", "shore", "youngs_modulus", "density")


PREPROCESS = ("crop", "pad")
OUTSIDE = {"crop": "NaN: pixels outside the centre square crop are not seen by the model (as in training)",
           "pad": "nothing: the whole image is predicted (padded to a square with its border colour)"}


@dataclass
class Prediction:
    maps: dict[str, np.ndarray]  # friction, shore (0-200 axis), youngs_modulus (Pa), density (kg/m^3): H x W
    mask: np.ndarray  # foreground the model saw (inside the crop), H x W bool
    mass_kg: float  # clamped to the training range when one is known
    preprocess: dict[str, Any] = field(default_factory=dict)  # mode, box [x0, y0, x1, y1] of the model's view, outside
    mass_raw_kg: float | None = None  # the mass head's value before the clamp
    out_of_range: dict[str, Any] = field(default_factory=dict)  # see check_ranges

    def grip_force(self) -> np.ndarray:
        """Minimum grip force F_n = m g / (2 mu) per pixel (N), for a two-finger pinch; NaN off the object."""
        with np.errstate(divide="ignore", invalid="ignore"):
            force = self.mass_kg * G / (2.0 * self.maps["friction"])
        return np.where(self.mask & (self.maps["friction"] > 0), force, np.nan).astype(np.float32)


def pad_to_square(rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    h, w = rgb.shape[:2]
    side = max(h, w)
    top, left = (side - h) // 2, (side - w) // 2
    border = np.median(np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]]), axis=0).astype(np.uint8)
    out = np.empty((side, side, 3), np.uint8)
    out[:] = border
    out[top:top + h, left:left + w] = rgb
    return out, (top, left, h, w)


def centre_square_box(h: int, w: int) -> tuple[int, int, int]:
    """(top, left, side) of the centre square, the crop training takes (training.data.preprocess)."""
    side = min(h, w)
    return (h - side) // 2, (w - side) // 2, side


def model_input(rgb: np.ndarray, side: int, mode: str = "crop") -> tuple[np.ndarray, dict[str, Any]]:
    """The side x side uint8 image the model sees, and where it lies in the input.

    geometry: square (side of the square before resizing), offset (top, left) of the input
    in that square (pad) or of that square in the input (crop)."""
    if mode not in PREPROCESS:
        raise UserError(f"preprocess must be one of {', '.join(PREPROCESS)}, not {mode!r}")
    h, w = rgb.shape[:2]
    if mode == "crop":
        top, left, sq = centre_square_box(h, w)
        square = rgb[top:top + sq, left:left + sq]
        box = [left, top, left + sq, top + sq]
    else:
        square, (top, left, _, _) = pad_to_square(rgb)
        sq, box = square.shape[0], [0, 0, w, h]
    interp = cv2.INTER_AREA if sq > side else cv2.INTER_LINEAR  # as training resizes
    return cv2.resize(np.ascontiguousarray(square), (side, side), interpolation=interp), \
        {"mode": mode, "square": sq, "offset": (top, left), "box": box}


def _to_input_frame(m: np.ndarray, geometry: dict[str, Any], h: int, w: int) -> np.ndarray:
    """A side x side map back to the input's H x W (NaN where the model did not look)."""
    sq, (top, left) = geometry["square"], geometry["offset"]
    m = cv2.resize(m.astype(np.float32), (sq, sq), interpolation=cv2.INTER_LINEAR)
    if geometry["mode"] == "pad":
        return m[top:top + h, left:left + w]
    full = np.full((h, w), np.nan, np.float32)
    full[top:top + sq, left:left + sq] = m
    return full


def check_ranges(maps: dict[str, np.ndarray], mask: np.ndarray, mass_raw: float,
                 ranges: dict[str, Any] | None) -> tuple[float, dict[str, Any], list[str]]:
    """(mass clamped to the training range, out_of_range report, warning lines).

    out_of_range: {"mass": {raw_kg, range_kg, clamped}, "maps": {name: {share, range}}}, the
    share being the fraction of object pixels outside the training split's label range."""
    if not ranges:
        return mass_raw, {"checked": False}, ["the checkpoint stores no training ranges (trained before they were "
                                              "recorded): predictions are not checked"]
    report: dict[str, Any] = {"checked": True, "maps": {}}
    warnings = []
    mass, mass_range = mass_raw, ranges.get("mass_kg")
    if mass_range:
        lo, hi = mass_range
        mass = min(max(mass_raw, lo), hi)
        report["mass"] = {"raw_kg": mass_raw, "range_kg": [lo, hi], "clamped": mass != mass_raw}
        if mass != mass_raw:
            warnings.append(f"mass {mass_raw:.3g} kg lies outside the training range {lo:.3g}-{hi:.3g} kg: "
                            f"clamped to {mass:.3g} kg")
    else:
        report["mass"] = {"raw_kg": mass_raw, "range_kg": None, "clamped": False}
        warnings.append("the training split had no masses: the mass head is untrained")
    for name in MAP_NAMES:
        r = ranges.get(name)
        values = maps[name][mask]
        values = values[np.isfinite(values)]
        if not r or not values.size:
            continue
        lo, hi = r
        # float32 maps against float64 bounds: a relative tolerance keeps exact bounds inside
        outside = (values < lo - 1e-4 * abs(lo)) | (values > hi + 1e-4 * abs(hi))
        share = float(outside.mean())
        report["maps"][name] = {"share": round(share, 6), "range": [lo, hi]}
        if share > 0:
            warnings.append(f"{name}: {share:.1%} of object pixels outside the training range {lo:.3g}-{hi:.3g}")
    return mass, report, warnings


class Predictor:
    """A trained run loaded once; `predict` takes batches of RGB arrays.

    preprocess: "crop" (default, as training) or "pad" (see the module docstring)."""

    def __init__(self, run: str | Path, *, device: str = "auto", which: str = "best", weights: str | None = None,
                 preprocess: str = "crop"):
        import torch

        from physlabel.training.checkpoint import checkpoint_dir, load_model, read_state_json

        if not Path(run).is_dir():
            raise UserError(f"checkpoint folder {run} does not exist (train one with `physlabel train`)")
        if preprocess not in PREPROCESS:
            raise UserError(f"--preprocess must be one of {', '.join(PREPROCESS)}")
        self.torch = torch
        self.preprocess = preprocess
        self.device = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                                   "cpu" if device == "auto" else device)
        self.model, self.config, self.norm = load_model(run, self.device, which=which, weights=weights)
        self.side = int(self.config["train"]["crop"])
        state = read_state_json(checkpoint_dir(run, which))
        self.train_ranges = state.get("train_ranges")

    def predict(self, rgbs: list[np.ndarray], masks: list[np.ndarray]) -> list[Prediction]:
        from physlabel.training.normalise import denormalise_maps

        torch = self.torch
        batch, geometry = [], []
        for rgb in rgbs:
            x, geo = model_input(rgb, self.side, self.preprocess)
            batch.append(x)
            geometry.append(geo)
        x = torch.from_numpy(np.stack(batch).transpose(0, 3, 1, 2).copy()).float().div_(255.0).to(self.device)
        with torch.inference_mode():
            out = self.model(x)
        maps = {k: v.float().cpu().numpy() for k, v in denormalise_maps(out["maps"].float(), self.norm).items()}
        masses = torch.exp(out["log_mass"].float()).cpu().numpy()
        results = []
        for i, geo in enumerate(geometry):
            h, w = rgbs[i].shape[:2]
            seen = np.zeros((h, w), bool)
            x0, y0, x1, y1 = geo["box"]
            seen[y0:y1, x0:x1] = True
            mask = masks[i] & seen
            full = {name: np.where(mask, _to_input_frame(maps[name][i], geo, h, w), np.nan).astype(np.float32)
                    for name in MAP_NAMES}
            raw = float(masses[i])
            mass, report, warnings = check_ranges(full, mask, raw, self.train_ranges)
            report["warnings"] = warnings
            results.append(Prediction(maps=full, mask=mask, mass_kg=mass, mass_raw_kg=raw, out_of_range=report,
                                      preprocess={"mode": geo["mode"], "box": geo["box"], "input_side": self.side,
                                                  "outside": OUTSIDE[geo["mode"]]}))
        return results


def foreground_of(rgb: np.ndarray, alpha: np.ndarray | None) -> tuple[np.ndarray, str]:
    """(object mask, "alpha" or "estimated"); ItemError when there is no object to predict."""
    if alpha is not None and (alpha > 0).any() and not (alpha > 0).all():
        return alpha > 0, "alpha"
    from physlabel.segment.foreground import estimate_foreground

    fg = estimate_foreground(rgb)
    if not fg.any():
        raise ItemError("no object found: the foreground estimate is empty (the image looks like background "
                        "only; give an RGBA image whose alpha marks the object)")
    return fg, "estimated"


def nearest_material(values: dict[str, float], table: MaterialTable) -> tuple[str, float]:
    """The material whose typical (mu, Shore axis / 200, log10 E, log10 rho) is closest."""
    def vec(mu, shore, e, rho):
        return np.array([mu, shore / 200.0, math.log10(max(e, 1.0)) / 4.0, math.log10(max(rho, 1.0)) / 2.0])
    target = vec(values["friction"], values["shore"], values["youngs_modulus"], values["density"])
    best, best_d = "", math.inf
    for m in table:
        ref = vec(m.friction.typ, float(hardness_axis(m.shore.typ, m.shore.scale)), m.youngs_modulus.typ, m.density.typ)
        d = float(np.linalg.norm(target - ref))
        if d < best_d:
            best, best_d = m.name, d
    return best, best_d


def regions_of(rgb: np.ndarray, mask: np.ndarray, cfg: Any = None) -> np.ndarray:
    """Part-like regions of the image, for the per-region summary: the classical segmenter,
    or the backend of a segment.stage.SegmentConfig (SAM2), with the segment stage's clean-up."""
    from physlabel.segment.postprocess import clean_part_map
    from physlabel.segment.stage import SegmentConfig, get_backend

    cfg = cfg or SegmentConfig(backend="classical")
    raw, scores = get_backend(cfg)(rgb, mask, None)
    parts, _ = clean_part_map(raw, mask, cfg.post.for_backend(cfg.effective_backend), scores)
    return parts


def summarize(pred: Prediction, regions: np.ndarray, table: MaterialTable) -> dict[str, Any]:
    force = pred.grip_force()
    total = int(pred.mask.sum())
    out_regions = []
    for rid in [int(r) for r in np.unique(regions) if r > 0]:
        sel = (regions == rid) & pred.mask
        if sel.sum() < MIN_REGION_SHARE * total:
            continue
        values = {k: float(np.nanmedian(pred.maps[k][sel])) for k in MAP_NAMES}
        material, distance = nearest_material(values, table)
        ys, xs = np.nonzero(sel)
        out_regions.append({"region": rid, "area_px": int(sel.sum()), "bbox": [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1],
                            **{k: round(v, 6) for k, v in values.items()}, "nearest_material": material,
                            "material_distance": round(distance, 4), "grip_force_n": round(float(np.nanmedian(force[sel])), 4)})
    best = min(out_regions, key=lambda r: r["grip_force_n"]) if out_regions else None
    return {"mass_kg": round(pred.mass_kg, 6),
            "mass_raw_kg": None if pred.mass_raw_kg is None else round(pred.mass_raw_kg, 6),
            "warnings": list(pred.out_of_range.get("warnings", [])),
            "out_of_range": {k: v for k, v in pred.out_of_range.items() if k != "warnings"},
            "preprocess": pred.preprocess, "regions": out_regions,
            "grasp": {"best_region": best["region"] if best else None,
                      "min_grip_force_n": best["grip_force_n"] if best else None,
                      "formula": "F_n = m g / (2 mu), two-finger pinch, g = 9.81 m/s^2"},
            "units": {"friction": "1", "shore": "0-200 axis (A 0-100, D 100-200)", "youngs_modulus": "Pa",
                      "density": "kg/m^3", "grip_force": "N"}}


def _heat(values: np.ndarray, mask: np.ndarray, lo: float, hi: float, log: bool) -> np.ndarray:
    v = np.log10(np.clip(values, 1e-12, None)) if log else values
    lo_, hi_ = (math.log10(max(lo, 1e-12)), math.log10(max(hi, 1e-12))) if log else (lo, hi)
    t = np.clip((np.nan_to_num(v, nan=lo_) - lo_) / max(hi_ - lo_, 1e-12), 0, 1)
    rgb = cv2.cvtColor(cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    rgb[~mask] = 255
    return rgb


def render_panel(rgb: np.ndarray, pred: Prediction, regions: np.ndarray, summary: dict[str, Any], *, tile: int = 256) -> np.ndarray:
    """Input | mu | Shore | E | rho | grip force, each with a colour bar and its unit."""
    force = pred.grip_force()
    specs = [("friction mu", pred.maps["friction"], "", False), ("Shore (0-200)", pred.maps["shore"], "", False),
             ("Young's E", pred.maps["youngs_modulus"], "Pa", True), ("density", pred.maps["density"], "kg/m3", True),
             ("grip force", force, "N", False)]
    h, w = rgb.shape[:2]
    scale = tile / max(h, w)
    size = (max(1, int(w * scale)), max(1, int(h * scale)))
    tiles = [cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)]
    font = cv2.FONT_HERSHEY_SIMPLEX
    for title, values, unit, log in specs:
        finite = values[np.isfinite(values)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if hi <= lo:
            hi = lo + (abs(lo) * 0.01 or 1.0)
        heat = cv2.resize(_heat(values, pred.mask, lo, hi, log), size, interpolation=cv2.INTER_NEAREST)
        bar = np.linspace(1, 0, size[1])[:, None].repeat(14, 1)
        bar_rgb = cv2.cvtColor(cv2.applyColorMap((bar * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
        canvas = np.full((size[1] + 40, size[0] + 70, 3), 255, np.uint8)
        canvas[20:20 + size[1], :size[0]] = heat
        canvas[20:20 + size[1], size[0] + 4:size[0] + 18] = bar_rgb
        cv2.putText(canvas, f"{title} {unit}".strip(), (2, 14), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, f"{hi:.3g}", (size[0] + 20, 30), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, f"{lo:.3g}", (size[0] + 20, 18 + size[1]), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        if title == "grip force" and summary["grasp"]["best_region"] is not None:
            best = cv2.resize((regions == summary["grasp"]["best_region"]).astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
            contours, _ = cv2.findContours(best, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(canvas[20:20 + size[1], :size[0]], contours, -1, (255, 0, 0), 2)
            cv2.putText(canvas, f"best contact: {summary['grasp']['min_grip_force_n']:.2f} N", (2, size[1] + 36),
                        font, 0.4, (200, 0, 0), 1, cv2.LINE_AA)
        tiles.append(canvas)
    if pred.preprocess.get("mode") == "crop" and pred.preprocess["box"] != [0, 0, w, h]:
        x0, y0, x1, y1 = (int(round(v * scale)) for v in pred.preprocess["box"])
        cv2.rectangle(tiles[0], (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)), (255, 0, 0), 1)
    height = max(t.shape[0] for t in tiles)
    padded = [np.vstack([t, np.full((height - t.shape[0], t.shape[1], 3), 255, np.uint8)]) for t in tiles]
    panel = np.hstack(padded)
    cv2.putText(panel, f"mass {pred.mass_kg:.3g} kg", (4, height - 6), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    # what the model saw, and every prediction outside the training ranges, in words
    mode = pred.preprocess.get("mode")
    notes = [((0, 0, 0), f"preprocess: {'centre crop (boxed; maps NaN outside it)' if mode == 'crop' else 'padded to a square'}")] \
        if mode else []
    notes += [((200, 0, 0), f"warning: {w_}") for w_ in summary.get("warnings", [])]
    if notes:
        strip = np.full((18 * len(notes) + 6, panel.shape[1], 3), 255, np.uint8)
        for i, (colour, text) in enumerate(notes):
            cv2.putText(strip, text, (4, 16 + 18 * i), font, 0.42, colour, 1, cv2.LINE_AA)
        panel = np.vstack([panel, strip])
    return panel


def output_names(paths: list[Path]) -> list[str]:
    """One distinct folder name per input: the file stem, with as many parent folders as it
    takes to tell it from the other inputs (a/000.png, b/000.png -> a-000, b-000); x.png
    beside x.jpg keeps its extension (x-png), and what is still equal (one file given twice,
    a-000.png beside a/000.png) gets a counter."""
    def clean(text: str) -> str:
        return re.sub(r"[^A-Za-z0-9._-]", "_", text).lstrip(".") or "_"

    full = [Path(os.path.abspath(p)) for p in paths]
    keys = [(*f.parent.parts[1:], f.stem) for f in full]
    used: set[str] = set()
    names = []
    for i, key in enumerate(keys):
        others = [k for j, k in enumerate(keys) if j != i]
        n = 1
        while n < len(key) and any(o != key and o[-n:] == key[-n:] for o in others):
            n += 1
        parts = list(key[-n:])
        if full[i].suffix and any(o == key for o in others):
            parts[-1] += "-" + full[i].suffix.lstrip(".")
        name = base = "-".join(clean(x) for x in parts)
        count = 1
        while name in used:
            count += 1
            name = f"{base}-{count}"
        used.add(name)
        names.append(name)
    return names


def predict_images(paths: Iterable[str | Path], run: str | Path, out_dir: str | Path, *, batch_size: int = 8,
                   device: str = "auto", table: MaterialTable | None = None, progress: bool = True,
                   preprocess: str = "crop") -> list[dict[str, Any]]:
    """Predict every image, results in input order; an input that cannot be predicted (unreadable,
    no object found, object outside the crop) gets an error entry and the others go on."""
    from tqdm import tqdm

    predictor = Predictor(run, device=device, preprocess=preprocess)
    table = table or load_table()
    out_dir = Path(out_dir)
    paths = [Path(p) for p in paths]
    names = output_names(paths)
    results: list[dict[str, Any] | None] = [None] * len(paths)
    bar = tqdm(total=len(paths), desc="predict", unit="img", disable=not progress)
    for start in range(0, len(paths), batch_size):
        chunk, rgbs, masks, sources = [], [], [], []
        for i in range(start, min(start + batch_size, len(paths))):
            try:
                rgb, fg, source = load_input(paths[i], preprocess)
            except ItemError as exc:
                results[i] = {"image": str(paths[i]), "error": str(exc)}
                bar.update(1)
                continue
            chunk.append(i)
            rgbs.append(rgb)
            masks.append(fg)
            sources.append(source)
        if not chunk:
            continue
        for i, rgb, source, pred in zip(chunk, rgbs, sources, predictor.predict(rgbs, masks)):
            broken = _not_finite(pred)
            results[i] = ({"image": str(paths[i]), "error": broken} if broken else
                          _write_outputs(paths[i], rgb, pred, out_dir / names[i], table, source))
            bar.update(1)
    bar.close()
    return [r for r in results if r is not None]


def _not_finite(pred: Prediction) -> str | None:
    """Why a prediction cannot be written (NaN or inf in its maps or mass: a checkpoint
    trained into divergence), or None."""
    bad = [name for name, m in pred.maps.items() if not np.isfinite(m[pred.mask] if m.shape == pred.mask.shape else m).all()]
    if not np.isfinite(pred.mass_kg):
        bad.append("mass_kg")
    return f"the model's {', '.join(bad)} are not finite numbers (NaN or inf): the checkpoint is broken" if bad else None


def load_input(path: Path, preprocess: str = "crop") -> tuple[np.ndarray, np.ndarray, str]:
    """(RGB, object mask, foreground source) of one input image; ItemError (with its reason)
    when it cannot be predicted: unreadable, no object found, object outside the crop."""
    img = load_image(path)
    fg, source = foreground_of(img.rgb, img.alpha)
    if preprocess == "crop":
        top, left, side = centre_square_box(*fg.shape)
        if not fg[top:top + side, left:left + side].any():
            raise ItemError("the object lies outside the centre square crop; try --preprocess pad")
    return img.rgb, fg, source


def _write_outputs(path: Path, rgb: np.ndarray, pred: Prediction, dest: Path, table: MaterialTable,
                   foreground: str) -> dict[str, Any]:
    regions = regions_of(rgb, pred.mask)
    summary = summarize(pred, regions, table)
    with atomic_path(dest / "maps.npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **pred.maps, mask=pred.mask, grip_force=pred.grip_force(), regions=regions)
    panel = render_panel(rgb, pred, regions, summary)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
    atomic_write_bytes(dest / "panel.png", buf.tobytes())
    record = {"image": str(path), "out": str(dest), "foreground": foreground, **summary}
    atomic_write_json(dest / "summary.json", record)
    return record
