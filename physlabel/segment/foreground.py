"""The object's foreground: the ingest mask when the view has one, else estimated.

Estimation assumes a product render: a light, near-uniform (possibly graded) backdrop.
The backdrop colour is fitted per channel as a plane a + b x + c y to the image border
(robustly, two passes), pixels far from it in Lab are object candidates, backdrop-like
regions connected to the border are background, and morphology plus hole filling
give one clean mask.
"""
from __future__ import annotations

import cv2
import numpy as np

from physlabel.errors import ItemError


def _lab(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill regions of background that do not touch the image border."""
    m = mask.astype(np.uint8)
    h, w = m.shape
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = m
    flood = pad.copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    return mask.astype(bool) | holes


def estimate_foreground(rgb: np.ndarray, *, threshold: float = 12.0, border: int = 4) -> np.ndarray:
    """Boolean object mask of a view without alpha or mask file."""
    h, w = rgb.shape[:2]
    lab = _lab(rgb)
    b = max(1, min(border, min(h, w) // 8))
    ring = np.zeros((h, w), bool)
    ring[:b], ring[-b:], ring[:, :b], ring[:, -b:] = True, True, True, True
    ys, xs = np.nonzero(ring)
    X = np.stack([np.ones_like(xs), xs / w, ys / h], 1).astype(np.float64)
    Y = lab[ys, xs].astype(np.float64)
    keep = np.ones(len(X), bool)
    for _ in range(2):  # refit without border pixels that belong to the object
        coef, *_ = np.linalg.lstsq(X[keep], Y[keep], rcond=None)
        res = np.linalg.norm(Y - X @ coef, axis=1)
        scale = max(1.5 * float(np.median(res[keep])) + 1e-6, 1.0)
        keep = res < max(3 * scale, threshold / 2)
        if keep.sum() < 0.3 * len(X):  # the object fills the border: no usable backdrop
            raise ItemError("no foreground mask and no uniform background to estimate one from")
    gy, gx = np.mgrid[0:h, 0:w]
    bg_model = coef[0] + coef[1] * (gx / w)[..., None] + coef[2] * (gy / h)[..., None]
    diff = lab - bg_model.astype(np.float32)
    diff[..., 0] *= 0.7  # soft shadows on the backdrop are darker, not another colour
    dist = np.sqrt((diff ** 2).sum(-1))
    noise = float(np.median(res[keep])) * 1.5
    thr = max(threshold, 4 * noise)
    similar = cv2.medianBlur((dist < thr).astype(np.uint8), 3)
    # background: backdrop-like pixels connected to the border
    k, cc = cv2.connectedComponents(similar, connectivity=4)
    border_ids = np.unique(np.concatenate([cc[0], cc[-1], cc[:, 0], cc[:, -1]]))
    bg = np.isin(cc, border_ids[border_ids > 0]) & (similar > 0)
    fg = ~bg
    r = max(1, min(h, w) // 128)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, kernel)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, kernel)
    # drop specks: keep components of at least 1 % of the largest
    k, cc, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if k <= 1:
        return np.zeros((h, w), bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    good = np.flatnonzero(areas >= max(0.01 * areas.max(), 16)) + 1
    return fill_holes(np.isin(cc, good))
