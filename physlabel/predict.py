"""`physlabel predict`: dense physical maps, mass and a grasp-force map from single images.

Any size and aspect: the image is padded to a square with its border colour (product
photos have light, uniform backgrounds), resized to the model's input side, and the
predicted maps are resized back and unpadded to the input's size. Foreground comes from
the alpha channel when there is one, else it is estimated. Per image the output folder
gets `maps.npz` (physical units), `panel.png`, and `summary.json` (mass, regions with the
nearest material, the best contact region and its grip force).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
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


@dataclass
class Prediction:
    maps: dict[str, np.ndarray]  # friction, shore (0-200 axis), youngs_modulus (Pa), density (kg/m^3): H x W
    mask: np.ndarray  # foreground, H x W bool
    mass_kg: float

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


class Predictor:
    """A trained run loaded once; `predict` takes batches of RGB arrays."""

    def __init__(self, run: str | Path, *, device: str = "auto", which: str = "best", weights: str | None = None):
        import torch

        from physlabel.training.checkpoint import load_model

        if not Path(run).is_dir():
            raise UserError(f"checkpoint folder {run} does not exist (train one with `physlabel train`)")
        self.torch = torch
        self.device = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                                   "cpu" if device == "auto" else device)
        self.model, self.config, self.norm = load_model(run, self.device, which=which, weights=weights)
        self.side = int(self.config["train"]["crop"])

    def predict(self, rgbs: list[np.ndarray], masks: list[np.ndarray]) -> list[Prediction]:
        from physlabel.training.normalise import denormalise_maps

        torch = self.torch
        batch, geometry = [], []
        for rgb in rgbs:
            square, box = pad_to_square(rgb)
            interp = cv2.INTER_AREA if square.shape[0] > self.side else cv2.INTER_LINEAR
            batch.append(cv2.resize(square, (self.side, self.side), interpolation=interp))
            geometry.append((square.shape[0], box))
        x = torch.from_numpy(np.stack(batch).transpose(0, 3, 1, 2).copy()).float().div_(255.0).to(self.device)
        with torch.inference_mode():
            out = self.model(x)
        maps = {k: v.float().cpu().numpy() for k, v in denormalise_maps(out["maps"].float(), self.norm).items()}
        masses = torch.exp(out["log_mass"].float()).cpu().numpy()
        results = []
        for i, (side, (top, left, h, w)) in enumerate(geometry):
            full = {}
            for name in MAP_NAMES:
                m = cv2.resize(maps[name][i].astype(np.float32), (side, side), interpolation=cv2.INTER_LINEAR)
                full[name] = np.where(masks[i], m[top:top + h, left:left + w], np.nan).astype(np.float32)
            results.append(Prediction(maps=full, mask=masks[i], mass_kg=float(masses[i])))
        return results


def foreground_of(rgb: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
    if alpha is not None and (alpha > 0).any() and not (alpha > 0).all():
        return alpha > 0
    from physlabel.segment.foreground import estimate_foreground

    fg = estimate_foreground(rgb)
    return fg if fg.any() else np.ones(rgb.shape[:2], bool)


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


def regions_of(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Part-like regions of the image (the classical segmenter), for the per-region summary."""
    from physlabel.segment.classical import ClassicalConfig, segment_classical
    from physlabel.segment.postprocess import PostConfig, clean_part_map

    raw, scores = segment_classical(rgb, mask, None, ClassicalConfig())
    parts, _ = clean_part_map(raw, mask, PostConfig().for_backend("classical"), scores)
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
    return {"mass_kg": round(pred.mass_kg, 6), "regions": out_regions,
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
    height = max(t.shape[0] for t in tiles)
    padded = [np.vstack([t, np.full((height - t.shape[0], t.shape[1], 3), 255, np.uint8)]) for t in tiles]
    panel = np.hstack(padded)
    cv2.putText(panel, f"mass {pred.mass_kg:.3g} kg", (4, height - 6), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return panel


def predict_images(paths: Iterable[str | Path], run: str | Path, out_dir: str | Path, *, batch_size: int = 8,
                   device: str = "auto", table: MaterialTable | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Predict every image; unreadable ones get an error entry and the others go on."""
    from tqdm import tqdm

    predictor = Predictor(run, device=device)
    table = table or load_table()
    out_dir = Path(out_dir)
    paths = [Path(p) for p in paths]
    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(paths), desc="predict", unit="img", disable=not progress)
    for start in range(0, len(paths), batch_size):
        chunk, rgbs, masks = [], [], []
        for path in paths[start:start + batch_size]:
            try:
                img = load_image(path)
            except ItemError as exc:
                results.append({"image": str(path), "error": str(exc)})
                bar.update(1)
                continue
            chunk.append(path)
            rgbs.append(img.rgb)
            masks.append(foreground_of(img.rgb, img.alpha))
        if not chunk:
            continue
        for path, rgb, pred in zip(chunk, rgbs, predictor.predict(rgbs, masks)):
            results.append(_write_outputs(path, rgb, pred, out_dir, table))
            bar.update(1)
    bar.close()
    return results


def _write_outputs(path: Path, rgb: np.ndarray, pred: Prediction, out_dir: Path, table: MaterialTable) -> dict[str, Any]:
    dest = out_dir / path.stem
    regions = regions_of(rgb, pred.mask)
    summary = summarize(pred, regions, table)
    with atomic_path(dest / "maps.npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **pred.maps, mask=pred.mask, grip_force=pred.grip_force(), regions=regions)
    panel = render_panel(rgb, pred, regions, summary)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
    atomic_write_bytes(dest / "panel.png", buf.tobytes())
    record = {"image": str(path), "out": str(dest), **summary}
    atomic_write_json(dest / "summary.json", record)
    return record
