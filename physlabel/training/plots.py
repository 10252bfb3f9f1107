"""Loss and metric curves as a PNG, drawn with OpenCV (no plotting library needed).

Left panel: train and validation loss per epoch. Right panel: validation normalised MAE of
the model and of the constant-prediction baseline.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)]  # RGB


def _panel(series: dict[str, Sequence[float]], title: str, size: tuple[int, int] = (480, 360)) -> np.ndarray:
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 15, 30, 40
    vals = [v for s in series.values() for v in s if v is not None and np.isfinite(v)]
    n = max((len(s) for s in series.values()), default=0)
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    if not vals or n == 0:
        return img
    lo, hi = min(vals), max(vals)
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    def xy(i: int, v: float) -> tuple[int, int]:
        x = left + (w - left - right) * (i / max(1, n - 1))
        y = (h - bottom) - (h - top - bottom) * (v - lo) / (hi - lo)
        return int(round(x)), int(round(y))
    for frac in (0.0, 0.5, 1.0):
        v = lo + frac * (hi - lo)
        cv2.putText(img, f"{v:.3g}", (2, xy(0, v)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"epoch 1..{n}", (w // 2 - 30, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (name, s) in enumerate(series.items()):
        colour = COLOURS[k % len(COLOURS)]
        pts = [xy(i, v) for i, v in enumerate(s) if v is not None and np.isfinite(v)]
        for a, b in zip(pts, pts[1:]):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
        cv2.putText(img, name, (w - right - 150, top + 15 + 15 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return img


def plot_curves(history: Sequence[dict], path: str | Path) -> None:
    """history: the per-epoch records of metrics.jsonl."""
    get = lambda key: [r.get(key) for r in history]  # noqa: E731
    left = _panel({"train loss": get("train_loss"), "val loss": get("val_loss")}, "loss")
    right = _panel({"val nMAE": get("val_nmae"), "constant baseline": get("baseline_nmae")},
                   "validation error (normalised MAE)")
    img = np.concatenate([left, right], axis=1)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
