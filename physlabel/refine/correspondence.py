"""Group (view, part) pairs into tracks: one track per physical part of the object.

Geometric when depth, intrinsics and poses exist: a part's pixels are unprojected with
their depth, reprojected into every other view, kept where that view's depth agrees (the
occlusion test), and counted per part they land on. Otherwise appearance: mean colour,
relative size and position inside the object's box. Either way pairs are merged greedily,
strongest evidence first, never putting two parts of one view into the same track.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

SAMPLES_PER_PART = 1500
DEPTH_TOLERANCE = 0.03  # relative: reprojected depth within 3 % of the other view's depth
MIN_OVERLAP = 0.25  # geometric edges weaker than this (in the stronger direction) are no evidence
MAX_APPEARANCE_COST = 0.35
JOIN_SHARE = 0.6  # a track that lies this much on another is a piece of its part (join_pieces)


@dataclass
class ViewParts:
    """One view's segmentation and, when known, its geometry."""

    name: str
    parts: np.ndarray  # H x W int, 0 = none
    rgb: np.ndarray
    depth: np.ndarray | None = None  # metres, 0 = unknown
    K: np.ndarray | None = None
    c2w: np.ndarray | None = None

    @property
    def has_geometry(self) -> bool:
        return self.depth is not None and self.K is not None and self.c2w is not None

    def part_ids(self) -> list[int]:
        return [int(p) for p in np.flatnonzero(np.bincount(self.parts.ravel())) if p > 0]


@dataclass
class Tracks:
    members: list[list[tuple[str, int]]]
    method: str  # geometric | appearance | single
    edges: list[dict] = field(default_factory=list)  # the evidence: {"a", "b", "weight"}

    def track_of(self) -> dict[tuple[str, int], int]:
        return {m: t for t, ms in enumerate(self.members) for m in ms}


def _reproject_overlaps(src: ViewParts, dst: ViewParts, rng: np.random.Generator) -> dict[tuple[int, int], float]:
    """Fraction of src part p's visible samples that land on dst part q."""
    out: dict[tuple[int, int], float] = {}
    Kinv = np.linalg.inv(src.K)
    w2c = np.linalg.inv(dst.c2w)
    H, W = dst.parts.shape
    for p in src.part_ids():
        ys, xs = np.nonzero((src.parts == p) & (src.depth > 0))
        if ys.size == 0:
            continue
        if ys.size > SAMPLES_PER_PART:
            pick = rng.choice(ys.size, SAMPLES_PER_PART, replace=False)
            ys, xs = ys[pick], xs[pick]
        z = src.depth[ys, xs].astype(np.float64)
        cam = (Kinv @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)) * z
        world = src.c2w[:3, :3] @ cam + src.c2w[:3, 3:4]
        cam_j = w2c[:3, :3] @ world + w2c[:3, 3:4]
        zj = cam_j[2]
        ahead = zj > 1e-6
        uv = dst.K @ cam_j
        u = np.round(uv[0] / np.where(ahead, zj, 1)).astype(np.int64)
        v = np.round(uv[1] / np.where(ahead, zj, 1)).astype(np.int64)
        inside = ahead & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, zj = u[inside], v[inside], zj[inside]
        d = dst.depth[v, u]
        visible = (d > 0) & (np.abs(d - zj) <= DEPTH_TOLERANCE * zj)
        if visible.sum() < 10:
            continue
        hits = np.bincount(dst.parts[v[visible], u[visible]].astype(np.int64))
        for q in np.flatnonzero(hits):
            if q > 0:
                out[(p, int(q))] = hits[q] / visible.sum()
    return out


def _appearance(view: ViewParts) -> dict[int, np.ndarray]:
    """Per part: mean Lab colour (scaled to ~[0, 1]), area share and centre in the object's box."""
    lab = cv2.cvtColor(view.rgb, cv2.COLOR_RGB2LAB).astype(np.float32) / 255.0
    fg = view.parts > 0
    ys, xs = np.nonzero(fg)
    x0, y0 = xs.min(), ys.min()
    scale = max(xs.max() - x0, ys.max() - y0, 1)
    total = fg.sum()
    feats = {}
    for p in view.part_ids():
        m = view.parts == p
        py, px = np.nonzero(m)
        feats[p] = np.concatenate([lab[m].mean(axis=0), [m.sum() / total],
                                   [(px.mean() - x0) / scale, (py.mean() - y0) / scale]])
    return feats


def _appearance_edges(views: list[ViewParts]) -> list[tuple[float, tuple[str, int], tuple[str, int]]]:
    feats = {v.name: _appearance(v) for v in views}
    weights = np.array([1.5, 1.0, 1.0, 1.0, 0.6, 0.6])  # colour matters most; size and position less
    edges = []
    for i, a in enumerate(views):
        for b in views[i + 1:]:
            for p, fa in feats[a.name].items():
                for q, fb in feats[b.name].items():
                    cost = float(np.sqrt((weights * (fa - fb) ** 2).sum()))
                    if cost <= MAX_APPEARANCE_COST:
                        edges.append((1.0 - cost / MAX_APPEARANCE_COST, (a.name, p), (b.name, q)))
    return edges


def build_tracks(views: list[ViewParts], *, seed: int = 0) -> Tracks:
    nodes = [(v.name, p) for v in views for p in v.part_ids()]
    if len(views) <= 1:
        return Tracks(members=[[n] for n in nodes], method="single")
    if all(v.has_geometry for v in views):
        rng = np.random.default_rng(seed)
        overlaps = {}
        for a in views:
            for b in views:
                if a is not b:
                    for (p, q), frac in _reproject_overlaps(a, b, rng).items():
                        overlaps[(a.name, p, b.name, q)] = frac
        edges = []
        for (an, p, bn, q), frac in overlaps.items():
            if an < bn:  # both directions must see some overlap; the stronger one counts
                back = overlaps.get((bn, q, an, p), 0.0)
                weight = max(frac, back) if min(frac, back) >= 0.1 else 0.0
                if weight >= MIN_OVERLAP:
                    edges.append((weight, (an, p), (bn, q)))
        members = join_pieces(_merge(nodes, edges), overlaps)
        method = "geometric"
    else:
        edges = _appearance_edges(views)
        members = _merge(nodes, edges)
        method = "appearance"
    return Tracks(members=members, method=method,
                  edges=[{"a": list(a), "b": list(b), "weight": round(w, 4)} for w, a, b in sorted(edges, reverse=True)])


def _lies_on(small: list[tuple[str, int]], big: list[tuple[str, int]], on: dict) -> float:
    """Mean over (member x of `small`, view u where `big` has members, u != x's view, x seen
    in u) of the share of x's samples that land on `big`'s members in u."""
    big_in: dict[str, set[int]] = {}
    for v, q in big:
        big_in.setdefault(v, set()).add(q)
    shares = []
    for v, p in small:
        for u, qs in big_in.items():
            if u != v and (v, p, u) in on:
                shares.append(sum(f for q, f in on[(v, p, u)].items() if q in qs))
    return float(np.mean(shares)) if shares else 0.0


def join_pieces(tracks: list[list[tuple[str, int]]], overlaps: dict) -> list[list[tuple[str, int]]]:
    """Second pass: a physical part split into several pieces in one view. The first pass
    puts one piece per view in a track; the other pieces end in tracks of their own that
    lie on it (their samples land on its members in the other views). A track joins the
    one it lies on by at least JOIN_SHARE; a piece of another part that only an
    under-segmented region of one view covers lies on it in that view alone and stays out."""
    on: dict[tuple[str, int, str], dict[int, float]] = {}
    for (an, p, bn, q), frac in overlaps.items():
        on.setdefault((an, p, bn), {})[q] = frac
    tracks = [list(t) for t in tracks]
    for _ in range(len(tracks)):
        best, pair = JOIN_SHARE, None
        for i, small in enumerate(tracks):
            for j, big in enumerate(tracks):
                if i != j and len(small) <= len(big):
                    share = _lies_on(small, big, on)
                    if share >= best:
                        best, pair = share, (i, j)
        if pair is None:
            break
        i, j = pair
        tracks[j] = sorted(tracks[j] + tracks[i])
        del tracks[i]
    return sorted(tracks, key=lambda g: g[0])


def _merge(nodes: list[tuple[str, int]], edges: list[tuple[float, tuple[str, int], tuple[str, int]]]) -> list[list[tuple[str, int]]]:
    """Greedy union, strongest edge first; a track never holds two parts of one view."""
    parent = {n: n for n in nodes}
    views_of = {n: {n[0]} for n in nodes}

    def find(n):
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for _, a, b in sorted(edges, key=lambda e: -e[0]):
        ra, rb = find(a), find(b)
        if ra == rb or views_of[ra] & views_of[rb]:
            continue
        parent[rb] = ra
        views_of[ra] |= views_of.pop(rb)
    groups: dict[tuple[str, int], list[tuple[str, int]]] = {}
    for n in nodes:
        groups.setdefault(find(n), []).append(n)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: g[0])
