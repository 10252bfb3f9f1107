"""Group (view, part) pairs into tracks: one track per physical part of the object.

Geometric when depth, intrinsics and poses exist: a part's pixels are unprojected with
their depth, reprojected into every other view, kept where that view's depth agrees (the
occlusion test), and counted per part they land on; an edge weighs both directions (the
geometric mean of the two shares), so a region over two parts matches the larger part's
regions of other views more strongly than the smaller part's. Otherwise appearance: mean colour,
relative size and position inside the object's box. Either way pairs are merged greedily,
strongest evidence first, never putting two parts of one view into the same track.

With geometry two more passes follow: `join_pieces` (a part split into pieces in one view:
each piece lies on the part's members in the other views) and `join_surfaces` (a part the
segmenter splits the same way in every view, box faces or a shell's inner and outer wall:
tracks of one colour that touch in 3-D and that some views' regions cover together).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from physlabel.imageio import part_ids_in

SAMPLES_PER_PART = 1500
DEPTH_TOLERANCE = 0.03  # relative: reprojected depth within 3 % of the other view's depth
# MIN_OVERLAP, JOIN_SHARE and MIN_BRIDGE were raised from 0.25 / 0.6 / 0.1 on 2026-12-20: pair precision
# rose on all nine synth corpora tried, the vote alone moved -0.018..+0.022 (docs/refine.md)
MIN_OVERLAP = 0.4  # edges weaker than this (geometric mean of the two directions' shares) are no evidence
MAX_APPEARANCE_COST = 0.35
JOIN_SHARE = 0.7  # a track that lies this much on another is a piece of its part (join_pieces)
# join_surfaces: tracks of one colour (chromaticity L1 and Lab a/b distance of the members'
# medians), in 3-D contact (share of either track's samples within CONTACT_RADIUS of the
# object's radius of the other's) and bridged (share of member x other view cases where at
# least BRIDGE_HIT of the member lands on the other track).
MAX_CHROMA = 0.005
MAX_AB = 3.0
CONTACT_RADIUS = 0.03
MIN_CONTACT = 0.3
BRIDGE_HIT = 0.2
MIN_BRIDGE = 0.15
TRACK_SAMPLES = 3000  # points per track for the contact test


@dataclass
class ViewParts:
    """One view's segmentation and, when known, its geometry."""

    name: str
    parts: np.ndarray  # H x W int, 0 = none
    rgb: np.ndarray
    depth: np.ndarray | None = None  # metres, 0 = unknown
    K: np.ndarray | None = None
    c2w: np.ndarray | None = None
    _ids: list[int] | None = field(default=None, init=False, repr=False, compare=False)
    _depth_pixels: dict | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def has_geometry(self) -> bool:
        return self.depth is not None and self.K is not None and self.c2w is not None

    def part_ids(self) -> list[int]:
        if self._ids is None:  # the maps do not change: counted once, not per pass and pair
            self._ids = part_ids_in(self.parts)
        return self._ids

    def depth_pixels(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Per part with depth somewhere, (ys, xs) of its pixels with depth, in row-major
        order (what np.nonzero of the part's mask gives), kept."""
        if self._depth_pixels is None:
            width = self.parts.shape[1]
            self._depth_pixels = {p: divmod(flat, width) for p, flat in
                                  _by_part(self.parts, (self.parts > 0) & (self.depth > 0)).items()}
        return self._depth_pixels


def _by_part(parts: np.ndarray, where: np.ndarray) -> dict[int, np.ndarray]:
    """Per part id, the flat indices of its pixels where `where`, row-major: one stable sort
    for all parts instead of one full-image mask per part."""
    flat = np.flatnonzero(where)
    labels = parts.ravel()[flat]
    order = np.argsort(labels, kind="stable")  # stable: row-major within a part
    flat, labels = flat[order], labels[order]
    if not len(labels):
        return {}
    starts = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
    ends = np.r_[starts[1:], len(labels)]
    return {int(labels[a]): flat[a:b] for a, b in zip(starts, ends)}


@dataclass
class Tracks:
    members: list[list[tuple[str, int]]]
    method: str  # geometric | appearance | single
    edges: list[dict] = field(default_factory=list)  # the evidence: {"a", "b", "weight"}

    def track_of(self) -> dict[tuple[str, int], int]:
        return {m: t for t, ms in enumerate(self.members) for m in ms}


def _world_samples(view: ViewParts, rng: np.random.Generator) -> dict[int, np.ndarray]:
    """Per part, up to SAMPLES_PER_PART of its pixels with depth, unprojected (3 x N, world)."""
    out = {}
    Kinv = np.linalg.inv(view.K)
    pixels = view.depth_pixels()
    for p in view.part_ids():
        if p not in pixels:
            continue
        ys, xs = pixels[p]
        if ys.size > SAMPLES_PER_PART:
            pick = rng.choice(ys.size, SAMPLES_PER_PART, replace=False)
            ys, xs = ys[pick], xs[pick]
        cam = (Kinv @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)) * view.depth[ys, xs].astype(np.float64)
        out[p] = view.c2w[:3, :3] @ cam + view.c2w[:3, 3:4]
    return out


def _reproject_overlaps(src: ViewParts, dst: ViewParts, rng: np.random.Generator) -> dict[tuple[int, int], float]:
    """Fraction of src part p's visible samples that land on dst part q (fresh samples per
    pair of views)."""
    out: dict[tuple[int, int], float] = {}
    w2c = np.linalg.inv(dst.c2w)
    H, W = dst.parts.shape
    for p, world in _world_samples(src, rng).items():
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


def all_overlaps(views: list[ViewParts], rng: np.random.Generator) -> dict[tuple[str, int, str, int], float]:
    """(view, part, other view, other part) -> share of the part's visible samples that
    land on the other part, for every ordered pair of views."""
    overlaps = {}
    for a in views:
        for b in views:
            if a is not b:
                for (p, q), frac in _reproject_overlaps(a, b, rng).items():
                    overlaps[(a.name, p, b.name, q)] = frac
    return overlaps


def build_tracks(views: list[ViewParts], *, seed: int = 0) -> Tracks:
    nodes = [(v.name, p) for v in views for p in v.part_ids()]
    if len(views) <= 1:
        return Tracks(members=[[n] for n in nodes], method="single")
    if all(v.has_geometry for v in views):
        rng = np.random.default_rng(seed)
        overlaps = all_overlaps(views, rng)
        edges = []
        for (an, p, bn, q), frac in overlaps.items():
            if an < bn:
                # both directions count (geometric mean): a region over two parts holds all
                # of the smaller part's samples, and by the stronger direction alone the
                # smaller part's regions of other views matched it as well as the larger's
                back = overlaps.get((bn, q, an, p), 0.0)
                weight = (frac * back) ** 0.5
                if weight >= MIN_OVERLAP:
                    edges.append((weight, (an, p), (bn, q)))
        members = join_surfaces(join_pieces(_merge(nodes, edges), overlaps), views, overlaps, rng)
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


def _colours(views: list[ViewParts]) -> dict[tuple[str, int], np.ndarray]:
    """Per (view, part): median chromaticity (r, g, b over their sum: free of shading) and
    median Lab a, b."""
    out = {}
    for v in views:
        lab = cv2.cvtColor(v.rgb, cv2.COLOR_RGB2LAB).reshape(-1, 3)
        rgb = v.rgb.reshape(-1, 3)
        for p, flat in _by_part(v.parts, v.parts > 0).items():  # a median needs the values, not their order
            part = rgb[flat].astype(np.float64) + 1.0
            chroma = part / part.sum(axis=1, keepdims=True)
            out[(v.name, p)] = np.concatenate([np.median(chroma, axis=0), np.median(lab[flat][:, 1:], axis=0)])
    return out


def _near(a: np.ndarray, b: np.ndarray, radius: float) -> float:
    """Share of points a (N x 3) with a point of b within about `radius`: b's cells of size
    radius / 2 and their neighbours (no k-d tree in the dependencies)."""
    cell = radius / 2
    origin = np.minimum(a.min(axis=0), b.min(axis=0)) - 2 * cell
    span = int(np.ceil(np.max(np.maximum(a.max(axis=0), b.max(axis=0)) - origin) / cell)) + 3

    def key(ijk):
        return (ijk[:, 0] * span + ijk[:, 1]) * span + ijk[:, 2]

    ib = np.floor((b - origin) / cell).astype(np.int64)
    offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    around = np.unique(key((ib[:, None, :] + offsets[None]).reshape(-1, 3)))
    return float(np.isin(key(np.floor((a - origin) / cell).astype(np.int64)), around).mean())


def _bridged(a: list[tuple[str, int]], b: list[tuple[str, int]], on: dict) -> float:
    """Share of (member x of one track, other view u where the other track has members)
    with at least BRIDGE_HIT of x's samples on the other track's members in u: how often
    one view's region covers both."""
    hits = cases = 0
    for src, dst in ((a, b), (b, a)):
        dst_in: dict[str, set[int]] = {}
        for u, q in dst:
            dst_in.setdefault(u, set()).add(q)
        for v, p in src:
            for u, qs in dst_in.items():
                if u != v:
                    cases += 1
                    hits += sum(f for q, f in on.get((v, p, u), {}).items() if q in qs) >= BRIDGE_HIT
    return hits / cases if cases else 0.0


def join_surfaces(tracks: list[list[tuple[str, int]]], views: list[ViewParts], overlaps: dict,
                  rng: np.random.Generator) -> list[list[tuple[str, int]]]:
    """Third pass: a part the segmenter splits the same way in every view (the faces of a
    box at a crease, a pot's outer and inner wall) ends in one track per surface, none
    lying on another. Two tracks are one part's surfaces when they have one colour, touch
    in 3-D and some views' regions cover both. Groups join by complete linkage (every
    track of one alike, touching and bridged with every track of the other), pairs in
    order of contact: single linkage would chain same-coloured neighbours (a bookcase's
    sides and shelves) into one track."""
    on: dict[tuple[str, int, str], dict[int, float]] = {}
    for (an, p, bn, q), frac in overlaps.items():
        on.setdefault((an, p, bn), {})[q] = frac
    colour = _colours(views)
    samples = {v.name: _world_samples(v, rng) for v in views}
    points = []
    for t in tracks:
        pts = np.concatenate([samples[v][p] for v, p in t if p in samples[v]] or [np.zeros((3, 0))], axis=1).T
        points.append(pts[rng.choice(len(pts), TRACK_SAMPLES, replace=False)] if len(pts) > TRACK_SAMPLES else pts)
    everything = np.concatenate(points)
    if not len(everything):
        return tracks
    radius = CONTACT_RADIUS * float(np.linalg.norm(everything.max(axis=0) - everything.min(axis=0))) / 2
    med = [np.median([colour[m] for m in t], axis=0) for t in tracks]
    alike: dict[tuple[int, int], float] = {}  # pair -> contact, for pairs that pass every test
    for i in range(len(tracks)):
        for j in range(i + 1, len(tracks)):
            d = np.abs(med[i] - med[j])
            if d[:3].sum() >= MAX_CHROMA or np.hypot(d[3], d[4]) >= MAX_AB or not len(points[i]) or not len(points[j]):
                continue
            contact = max(_near(points[i], points[j], radius), _near(points[j], points[i], radius))
            if contact > MIN_CONTACT and _bridged(tracks[i], tracks[j], on) > MIN_BRIDGE:
                alike[(i, j)] = contact
    group = list(range(len(tracks)))
    for i, j in sorted(alike, key=lambda ij: -alike[ij]):
        gi, gj = group[i], group[j]
        if gi == gj:
            continue
        a = [t for t in range(len(tracks)) if group[t] == gi]
        b = [t for t in range(len(tracks)) if group[t] == gj]
        if all((min(x, y), max(x, y)) in alike for x in a for y in b):
            group = [gi if g == gj else g for g in group]
    joined: dict[int, list[tuple[str, int]]] = {}
    for t, g in enumerate(group):
        joined.setdefault(g, []).extend(tracks[t])
    return sorted((sorted(t) for t in joined.values()), key=lambda g: g[0])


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
