"""Overlay previews: parts coloured and numbered, one tile per view, one PNG per object."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from physlabel.fsutil import atomic_write_bytes


def palette(n: int) -> np.ndarray:
    hues = (np.arange(n + 1) * 0.618034) % 1.0
    hsv = np.stack([hues * 179, np.full(n + 1, 200), np.full(n + 1, 255)], 1).astype(np.uint8)
    rgb = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]
    rgb[0] = 0
    return rgb


def overlay(rgb: np.ndarray, parts: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    pal = palette(int(parts.max()))
    out = rgb.astype(np.float32)
    m = parts > 0
    out[m] = (1 - alpha) * out[m] + alpha * pal[parts[m]]
    out = out.astype(np.uint8)
    edges = cv2.morphologyEx(parts.astype(np.uint16), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    out[edges] = 0
    scale = max(0.35, min(rgb.shape[:2]) / 400)
    for pid in range(1, int(parts.max()) + 1):
        ys, xs = np.nonzero(parts == pid)
        if ys.size == 0:
            continue
        k = int(np.argmin((ys - ys.mean()) ** 2 + (xs - xs.mean()) ** 2))  # a pixel of the part near its centre
        org = (int(xs[k]) - 4, int(ys[k]) + 4)
        cv2.putText(out, str(pid), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(out, str(pid), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def write_preview(path: Path, views: list[tuple[str, np.ndarray, np.ndarray]], tile: int = 256, cols: int = 4) -> None:
    tiles = []
    for name, rgb, parts in views:
        img = overlay(rgb, parts)
        s = tile / max(img.shape[:2])
        img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
        canvas = np.full((tile + 20, tile, 3), 255, np.uint8)
        canvas[20:20 + img.shape[0], :img.shape[1]] = img
        cv2.putText(canvas, name, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(canvas)
    while len(tiles) % cols and len(tiles) > cols:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)]
    sheet = np.concatenate(rows, 0)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if ok:
        atomic_write_bytes(path, buf.tobytes())
