"""The weight-free segmenter: watershed superpixels merged by colour, texture, edges and depth.

1. Edge-preserving smoothing (bilateral) and CIE Lab.
2. Superpixels: a grid of seeds on the foreground flooded by OpenCV's colour watershed.
3. A region adjacency graph; the cost of merging two neighbours combines the mean edge
   strength along their shared boundary (colour gradient, plus the relative depth jump
   when a depth map exists) with the distance of their mean colours and of their
   texture (standard deviation of L). Lightness counts less than chroma, so shading on
   one part does not split it.
4. Greedy merging of the cheapest pair until the cheapest costs more than the threshold;
   boundary sums are additive, so merged regions keep exact statistics.
The raw labels then go through the shared post-processing (postprocess.py).
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass

import cv2
import numpy as np

from physlabel.segment.postprocess import fill_nearest

MAX_SIDE = 640  # larger views are segmented at this size and the labels upsampled


@dataclass(frozen=True)
class ClassicalConfig:
    superpixels: int = 400
    threshold: float = 9.0  # merge cost (about a Lab distance) at which merging stops
    edge_weight: float = 0.6
    colour_weight: float = 1.0
    texture_weight: float = 0.5
    lightness_weight: float = 0.5
    depth_weight: float = 40.0  # cost per unit of relative depth jump across a boundary


def _weighted_lab(rgb: np.ndarray, lw: float) -> np.ndarray:
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    lab[..., 0] *= lw
    return lab


def superpixels(rgb_smooth: np.ndarray, fg: np.ndarray, n: int) -> np.ndarray:
    """Watershed superpixels inside fg (ids >= 1), 0 elsewhere."""
    h, w = fg.shape
    area = int(fg.sum())
    step = max(3, int(round(np.sqrt(area / max(n, 1)))))
    markers = np.zeros((h, w), np.int32)
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    ys, xs = ys.ravel(), xs.ravel()
    inside = fg[ys, xs]
    ys, xs = ys[inside], xs[inside]
    markers[ys, xs] = np.arange(1, len(ys) + 1)
    # every foreground component gets at least one seed
    k, cc = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)
    seeded = set(np.unique(cc[ys, xs]).tolist())
    nxt = len(ys) + 1
    for c in range(1, k):
        if c not in seeded:
            yy, xx = np.nonzero(cc == c)
            markers[yy[len(yy) // 2], xx[len(xx) // 2]] = nxt
            nxt += 1
    bg_id = nxt
    markers[~fg] = bg_id
    cv2.watershed(cv2.cvtColor(rgb_smooth, cv2.COLOR_RGB2BGR), markers)
    markers[(markers == bg_id) | (markers < 0)] = 0
    markers[~fg] = 0
    return fill_nearest(markers, fg & (markers == 0))


class _Graph:
    def __init__(self, labels, lab, edge, cfg: ClassicalConfig):
        n = int(labels.max()) + 1
        flat = labels.ravel()
        self.area = np.bincount(flat, minlength=n).astype(np.float64)
        self.sum = np.stack([np.bincount(flat, lab[..., c].ravel(), n) for c in range(3)], 1)
        L = lab[..., 0].ravel().astype(np.float64)
        self.sumL2 = np.bincount(flat, L * L, n)
        a = np.concatenate([labels[:, :-1].ravel(), labels[:-1, :].ravel()]).astype(np.int64)
        b = np.concatenate([labels[:, 1:].ravel(), labels[1:, :].ravel()]).astype(np.int64)
        e = np.concatenate([np.maximum(edge[:, :-1], edge[:, 1:]).ravel(),
                            np.maximum(edge[:-1, :], edge[1:, :]).ravel()]).astype(np.float64)
        keep = (a != b) & (a > 0) & (b > 0)
        a, b, e = a[keep], b[keep], e[keep]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        key = lo * n + hi
        uniq, inv = np.unique(key, return_inverse=True)
        esum = np.bincount(inv, e)
        ecnt = np.bincount(inv)
        self.nbr: list[dict[int, list[float]]] = [dict() for _ in range(n)]
        for k, s, c in zip(uniq.tolist(), esum.tolist(), ecnt.tolist()):
            i, j = divmod(k, n)
            self.nbr[i][j] = [s, c]
            self.nbr[j][i] = [s, c]
        self.cfg = cfg
        self.parent = np.arange(n)
        self.version = np.zeros(n, np.int64)

    def _std(self, i):
        m = self.sum[i, 0] / self.area[i]
        return np.sqrt(max(self.sumL2[i] / self.area[i] - m * m, 0.0))

    def cost(self, i, j):
        s, c = self.nbr[i][j]
        mi, mj = self.sum[i] / self.area[i], self.sum[j] / self.area[j]
        cfg = self.cfg
        return (cfg.edge_weight * s / c + cfg.colour_weight * float(np.linalg.norm(mi - mj))
                + cfg.texture_weight * abs(self._std(i) - self._std(j)))

    def merge_all(self, threshold: float) -> np.ndarray:
        heap = [(self.cost(i, j), i, j, 0, 0) for i in range(len(self.nbr)) for j in self.nbr[i] if i < j]
        heapq.heapify(heap)
        while heap:
            c, i, j, vi, vj = heapq.heappop(heap)
            if c > threshold:
                break
            if self.version[i] != vi or self.version[j] != vj or self.parent[i] != i or self.parent[j] != j:
                continue
            # merge j into i
            self.parent[j] = i
            self.area[i] += self.area[j]
            self.sum[i] += self.sum[j]
            self.sumL2[i] += self.sumL2[j]
            for k, (s, cnt) in self.nbr[j].items():
                del self.nbr[k][j]
                if k == i:
                    continue
                acc = self.nbr[i].setdefault(k, [0.0, 0])
                acc[0] += s
                acc[1] += cnt
                self.nbr[k][i] = acc
            self.nbr[j] = {}
            self.version[i] += 1
            for k in self.nbr[i]:
                heapq.heappush(heap, (self.cost(i, k), i, k, self.version[i], self.version[k]) if i < k
                               else (self.cost(k, i), k, i, self.version[k], self.version[i]))
        root = self.parent.copy()
        for _ in range(64):
            nxt = root[root]
            if np.array_equal(nxt, root):
                break
            root = nxt
        return root

    def scores(self, root: np.ndarray) -> dict[int, float]:
        """Per final region: how clearly it stands apart (cheapest neighbour cost / 2 thresholds)."""
        out = {}
        for r in np.unique(root[1:]):
            costs = [self.cost(int(r), k) for k in self.nbr[int(r)]]
            out[int(r)] = float(min(1.0, (min(costs) if costs else 2 * self.cfg.threshold) / (2 * self.cfg.threshold)))
        return out


def segment_classical(rgb: np.ndarray, fg: np.ndarray, depth: np.ndarray | None = None,
                      cfg: ClassicalConfig = ClassicalConfig()) -> tuple[np.ndarray, dict[int, float]]:
    """Raw part labels (0 outside fg) and a score per label."""
    h, w = fg.shape
    scale = min(1.0, MAX_SIDE / max(h, w))
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        fg_s = cv2.resize(fg.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        depth = None if depth is None else cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
    else:
        fg_s = fg
    smooth = cv2.bilateralFilter(np.ascontiguousarray(rgb), 5, 25, 5)
    lab = _weighted_lab(smooth, cfg.lightness_weight)
    gx = cv2.Sobel(lab, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(lab, cv2.CV_32F, 0, 1, ksize=3)
    edge = np.sqrt((gx ** 2 + gy ** 2).sum(-1)) / 4.0
    if depth is not None and (depth > 0).any():
        d = depth.astype(np.float32)
        valid = d > 0
        dx = np.abs(np.diff(d, axis=1, append=d[:, -1:]))
        dy = np.abs(np.diff(d, axis=0, append=d[-1:, :]))
        rel = np.maximum(dx, dy) / np.maximum(d, 1e-3)
        rel[~valid] = 0
        rel = cv2.dilate(np.minimum(rel, 0.2), np.ones((2, 2), np.uint8))
        edge = edge + cfg.depth_weight * rel
    sp = superpixels(smooth, fg_s, cfg.superpixels)
    graph = _Graph(sp, lab, edge, cfg)
    root = graph.merge_all(cfg.threshold)
    labels = root[sp].astype(np.int32)
    labels[sp == 0] = 0
    scores = graph.scores(root)
    if scale < 1.0:
        labels = cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)
        labels[~fg] = 0
        labels = fill_nearest(labels, fg & (labels == 0))
    return labels, scores
