"""Shared post-processing: candidate masks or raw labels -> one clean part map per view.

Every foreground pixel ends in exactly one part (0 = no part, only outside the
foreground); fragments below the minimum area and thin slivers are absorbed into the
neighbour they share the longest boundary with; uncovered foreground (holes, gaps
between masks) takes the nearest part; the number of parts is capped by merging the
smallest into their neighbours; ids are renumbered 1..n by decreasing area.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import cv2
import numpy as np


# per backend defaults of the fields left None: the classical segmenter's thin parts
# (legs, stems 2-3 px at 256 px) survive only with a small minimum area and no sliver test;
# its strips of mixed pixels (up to about 2 px wide at its 256 px working side) are merged
BACKEND_POST_DEFAULTS = {"sam2": {"min_part_area": 0.004, "sliver_width": 1, "strip_width": 0.0},
                         "classical": {"min_part_area": 0.001, "sliver_width": 0, "strip_width": 0.008}}
STRIP_MAX_AREA = 0.02  # a strip is below this fraction of the foreground
STRIP_MAX_OUTLINE = 0.5  # ... and at most this share of its boundary is the object's outline


@dataclass(frozen=True)
class PostConfig:
    min_part_area: float | None = None  # fraction of the foreground (and at least min_part_pixels);
    # None: the backend's default (sam2 0.004, classical 0.001)
    min_part_pixels: int = 16
    max_parts: int = 32
    sliver_width: int | None = None  # a part that an opening of this radius removes (>85 %) is a
    # sliver; 0 = no sliver test; None: the backend's default (sam2 1, classical 0)
    # a strip: a part below STRIP_MAX_AREA of the foreground whose mean width (2 x area /
    # boundary length) is at most this fraction of the view's longer side, and whose boundary
    # lies mostly against other parts (a leg or a stem lies against the background): the
    # blended pixels along a colour edge or a shading band; it joins the neighbour it shares
    # the most boundary with. 0 = off; None: the backend's default (sam2 0, classical 0.008)
    strip_width: float | None = None

    def for_backend(self, backend: str) -> "PostConfig":
        """This config with the None fields set to the backend's defaults (sam2's for others)."""
        defaults = BACKEND_POST_DEFAULTS.get(backend, BACKEND_POST_DEFAULTS["sam2"])
        return replace(self, **{k: v for k, v in defaults.items() if getattr(self, k) is None})


def masks_to_labels(masks: Sequence[np.ndarray], scores: Sequence[float], fg: np.ndarray) -> tuple[np.ndarray, dict[int, float]]:
    """Overlapping boolean masks -> label map: larger masks first, smaller ones painted on top
    (SAM returns wholes and their parts); ties keep the higher score on top."""
    labels = np.zeros(fg.shape, np.int32)
    order = sorted(range(len(masks)), key=lambda i: (-int(masks[i].sum()), float(scores[i])))
    out_scores = {}
    for n, i in enumerate(order, start=1):
        m = masks[i] & fg
        if m.any():
            labels[m] = n
            out_scores[n] = float(scores[i])
    return labels, out_scores


def nearest_pixel(known: np.ndarray) -> np.ndarray:
    """Per pixel (h, w): the flat index of the nearest `known` pixel (itself where known)."""
    src = np.where(known, 0, 1).astype(np.uint8)
    _, idx = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    flat = np.flatnonzero(known.ravel())
    lut = np.zeros(int(idx.max()) + 1, np.int64)
    lut[idx.ravel()[flat]] = flat
    return lut[idx]


def fill_nearest(labels: np.ndarray, todo: np.ndarray) -> np.ndarray:
    """Give each `todo` pixel the label of the nearest labelled (label > 0, not todo) pixel."""
    known = (labels > 0) & ~todo
    if not todo.any() or not known.any():
        return labels
    out = labels.copy()
    out[todo] = labels.ravel()[nearest_pixel(known)[todo]]
    return out


def adjacency(labels: np.ndarray) -> np.ndarray:
    """(n+1) x (n+1) counts of 4-neighbour pixel pairs between labels (0 included)."""
    n = int(labels.max()) + 1
    a = np.concatenate([labels[:, :-1].ravel(), labels[:-1, :].ravel()]).astype(np.int64)
    b = np.concatenate([labels[:, 1:].ravel(), labels[1:, :].ravel()]).astype(np.int64)
    diff = a != b
    a, b = a[diff], b[diff]
    m = np.bincount(a * n + b, minlength=n * n).reshape(n, n)
    return m + m.T


def merge_into_neighbours(labels: np.ndarray, small: np.ndarray) -> np.ndarray:
    """Merge each label flagged in `small` (bool per label id) into the non-small neighbour
    with the longest shared boundary (a small-only neighbourhood: the largest neighbour)."""
    for _ in range(8):
        n = int(labels.max()) + 1
        small = np.resize(small, n) if small.size < n else small[:n]
        ids = np.flatnonzero(small[1:]) + 1
        if ids.size == 0:
            break
        adj = adjacency(labels)
        adj[:, 0] = 0
        area = np.bincount(labels.ravel(), minlength=n)
        lut = np.arange(n)
        changed = False
        for i in ids:
            if area[i] == 0:
                continue
            cand = adj[i].copy()
            cand[i] = 0
            big = cand * ~small
            target = int(np.argmax(big)) if big.max() > 0 else (int(np.argmax(cand * (area > 0))) if cand.max() > 0 else 0)
            if target and target != i:
                lut[i] = target
                changed = True
        # resolve chains (a -> b -> c)
        for _ in range(n):
            nxt = lut[lut]
            if np.array_equal(nxt, lut):
                break
            lut = nxt
        labels = lut[labels].astype(np.int32)
        if not changed:
            break
        area = np.bincount(labels.ravel(), minlength=n)
        small = small & (area > 0)
    return labels


def _slivers(labels: np.ndarray, radius: int) -> np.ndarray:
    n = int(labels.max()) + 1
    area = np.bincount(labels.ravel(), minlength=n)
    if radius <= 0:
        return np.zeros(n, bool)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * radius + 1, 2 * radius + 1))
    # erosion of each label region: a pixel survives when its whole window has the same label
    lab = labels.astype(np.float32)
    same = (cv2.erode(lab, kernel) == lab) & (cv2.dilate(lab, kernel) == lab)
    core = np.bincount(labels[same].ravel(), minlength=n)
    out = (area > 0) & (core < 0.15 * area)
    out[0] = False
    return out


def _strips(labels: np.ndarray, width: float, max_area: float) -> np.ndarray:
    """Per label id: is it a strip (PostConfig.strip_width)? 0 (outside the foreground)
    counts as the outline; the image border is no boundary."""
    n = int(labels.max()) + 1
    area = np.bincount(labels.ravel(), minlength=n)
    adj = adjacency(labels)
    boundary = adj.sum(axis=1)
    out = (area > 0) & (area < max_area) & (2 * area <= width * boundary) & (adj[:, 0] <= STRIP_MAX_OUTLINE * boundary)
    out[0] = False
    return out


def renumber(labels: np.ndarray) -> np.ndarray:
    """Ids 1..n by decreasing area; 0 stays 0."""
    n = int(labels.max()) + 1
    area = np.bincount(labels.ravel(), minlength=n)
    area[0] = 0
    order = [i for i in np.argsort(-area, kind="stable") if area[i] > 0 and i != 0]
    lut = np.zeros(n, np.int32)
    lut[order] = np.arange(1, len(order) + 1)
    return lut[labels]


def clean_part_map(labels: np.ndarray, fg: np.ndarray, cfg: PostConfig = PostConfig(),
                   scores: dict[int, float] | None = None) -> tuple[np.ndarray, list[dict]]:
    """Raw labels (may leave foreground uncovered) -> clean part map and per-part info."""
    cfg = cfg.for_backend("sam2")  # fields still None: the sam2 (original) defaults
    fg = fg.astype(bool)
    raw = np.where(fg, labels, 0).astype(np.int32)
    if not raw.any():
        raw = fg.astype(np.int32)  # nothing proposed: the whole object is one part
    # split every label into connected components so fragments can be judged on their own
    comp = np.zeros_like(raw)
    parent_of: list[int] = [0]
    nxt = 1
    for lab in np.unique(raw):
        if lab == 0:
            continue
        k, cc = cv2.connectedComponents((raw == lab).astype(np.uint8), connectivity=8)
        m = cc > 0
        comp[m] = cc[m] + nxt - 1
        parent_of.extend([int(lab)] * (k - 1))
        nxt += k - 1
    parent_of_arr = np.asarray(parent_of, np.int64)
    min_area = max(cfg.min_part_pixels, int(round(cfg.min_part_area * fg.sum())))
    area = np.bincount(comp.ravel(), minlength=nxt)
    small = area < min_area
    small[0] = False
    # drop small fragments, then fill them and every uncovered foreground pixel from neighbours
    comp[small[comp]] = 0
    comp = fill_nearest(comp, fg & (comp == 0))
    # components of one original label are one part again (a chair's four legs)
    labels = parent_of_arr[comp].astype(np.int32)
    labels = renumber(labels)
    # slivers and parts below the minimum area (after merging components)
    for _ in range(3):
        n = int(labels.max()) + 1
        area = np.bincount(labels.ravel(), minlength=n)
        bad = (area < min_area) | _slivers(labels, cfg.sliver_width)
        bad[0] = False
        if not bad.any() or bad[1:].all() and n == 2:
            break
        if bad[1:].all():  # keep the largest part
            bad[int(np.argmax(area[1:])) + 1] = False
        labels = renumber(merge_into_neighbours(labels, bad))
    if cfg.strip_width > 0:  # after the slivers: what is left are parts, and strips between them
        width, max_area = cfg.strip_width * max(fg.shape), STRIP_MAX_AREA * float(fg.sum())
        for _ in range(4):
            strip = _strips(labels, width, max_area)
            if not strip.any() or strip.sum() >= int(labels.max()):  # never the last part
                break
            labels = renumber(merge_into_neighbours(labels, strip))
    # cap the number of parts: merge the smallest into neighbours
    while int(labels.max()) > cfg.max_parts:
        n = int(labels.max()) + 1
        area = np.bincount(labels.ravel(), minlength=n)
        excess = n - 1 - cfg.max_parts
        order = np.argsort(area[1:])[:excess] + 1
        bad = np.zeros(n, bool)
        bad[order] = True
        labels = renumber(merge_into_neighbours(labels, bad))
    labels[~fg] = 0
    return labels, part_info(labels, raw, scores)


def part_info(labels: np.ndarray, raw: np.ndarray, scores: dict[int, float] | None) -> list[dict]:
    """[{id, area, bbox [x0, y0, x1, y1] (exclusive end), score}] per part."""
    info = []
    n = int(labels.max())
    for pid in range(1, n + 1):
        m = labels == pid
        ys, xs = np.nonzero(m)
        if ys.size == 0:
            continue
        if scores:
            src, counts = np.unique(raw[m], return_counts=True)
            vals = np.asarray([scores.get(int(s), 0.0) for s in src])
            score = float((vals * counts).sum() / counts.sum())
        else:
            score = 1.0
        info.append({"id": pid, "area": int(ys.size),
                     "bbox": [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1],
                     "score": round(score, 4)})
    return info
