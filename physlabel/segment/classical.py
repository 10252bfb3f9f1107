"""The weight-free segmenter: superpixels merged by colour, texture, edges and geometry.

1. The view is worked on at most `work_side` pixels a side (labels are upsampled with
   nearest neighbour at the end); edge-preserving smoothing (bilateral) and CIE Lab.
2. Geometry, when a depth map exists (geometry.py): surface points back-projected with K
   (a 45 deg field of view is assumed without K), normals, and per 4-neighbour pixel pair a
   depth-discontinuity strength and a crease strength split into convex and concave.
3. Superpixels: a grid of seeds on the foreground flooded by OpenCV's colour watershed,
   then cut along depth discontinuities and creases, so no superpixel crosses them.
4. A region adjacency graph built in one pass over horizontal/vertical neighbour pairs
   (np.unique of the label pairs). The cost of merging two neighbours combines the mean
   colour edge strength along their shared boundary with the distance of their mean
   colours and texture (standard deviation of L; lightness counts less than chroma, so
   shading on one part does not split it), plus the mean depth-discontinuity, concave
   crease and convex crease strengths along the boundary. Chroma is compared after
   dividing by L* + 16 (what a change of illumination scales it by), so a lit and a
   shadowed face of one finish look alike. Concave creases (where two
   parts meet: the normals across the boundary point towards each other) and depth jumps
   cost much more than convex ones (the faces of one box-shaped part). The distance of
   the regions' mean texture orientation (structure tensor) adds a cost too: each part's
   texture has its own frame, so same-finish parts usually differ in grain direction.
5. Greedy merging of the cheapest pair until the cheapest costs more than the threshold;
   boundary sums are additive, so merged regions keep exact statistics. Fragments still
   below a minimum area join their cheapest neighbour; so do regions below a larger area
   (fragment_area) whose cheapest neighbour costs at most fragment_cost x the threshold
   (the pieces highlights, shadows and shading bands cut off a part in photos, while a
   small part of its own colour or behind a crease stays); neighbouring fragments join
   each other at a higher cost (the pieces a shiny surface breaks into); then regions that do not touch
   but look alike, have alike shapes and stand at one height (four legs) are grouped into
   one part, and so are alike fragments (both below fragment_area) whatever their shapes.
The raw labels then go through the shared post-processing (postprocess.py).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from physlabel.segment.geometry import PairCues, pair_cues
from physlabel.segment.postprocess import fill_nearest, nearest_pixel


@dataclass(frozen=True)
class ClassicalConfig:
    superpixels: int = 800
    threshold: float = 18.0  # merge cost (about a Lab chroma distance) at which merging stops, with depth
    edge_weight: float = 0.2
    colour_weight: float = 1.0
    texture_weight: float = 0.1
    lightness_weight: float = 0.2  # shading changes lightness far more than chroma
    depth_weight: float = 16.0  # cost of a boundary that lies entirely on depth jumps
    concave_weight: float = 40.0  # ... entirely on concave creases (where parts meet)
    convex_weight: float = -4.0  # ... entirely on convex creases (faces of one part: a bonus)
    crease_deg: float = 30.0  # normal angle at which a crease counts fully (half at 2/3 of it)
    # texture frame: distance of the regions' mean dominant texture orientation (double-angle
    # vector weighted by coherence, 0..2): same-finish parts have their own grain direction
    orient_weight: float = 12.0
    orient_window: int = 5  # box filter (pixels) of the structure tensor
    # a small region's mean orientation is noise (a few pixels always look coherent): the
    # orientation term is scaled by a / (a + orient_area), a = the smaller region's pixels
    orient_area: float = 60.0
    # regions below this fraction of the foreground (and 4 px) after merging join their
    # cheapest neighbour: a fragment belongs to what it looks like; 0 disables
    absorb_area: float = 0.001
    # then regions below fragment_area of the foreground join their cheapest neighbour when
    # that costs at most fragment_cost x the threshold: the pieces that highlights, shadows,
    # shading bands along the silhouette and texture cut off a part in photos (docs/segment.md:
    # about 30 % fewer parts at the same best-match IoU; 1.4 reaches 0.70 on photo seed 0 but
    # its extra fragments chain alike pieces into one: a real motorcycle's wheels and engine
    # as half of it); 0 disables
    fragment_area: float = 0.02
    fragment_cost: float = 1.7
    # then neighbouring fragments (both below fragment_area) join each other, cheapest first,
    # when that costs at most fragment_cluster_cost x the threshold and the joined region
    # stays within fragment_cluster_area of the foreground (no chain across the object): a
    # shiny or busy surface (a metal spoon mirroring a cup and a saucer) breaks into many
    # small pieces of unrelated colours, none cheap to join to a large neighbour
    # (scikit-image's coffee cup: 25 -> 18 parts; the synth corpora moved by -0.0006 to
    # +0.0015; 5 x the threshold: the photo corpus without depth lost up to 0.0012);
    # 0 disables
    fragment_cluster_cost: float = 3.0
    fragment_cluster_area: float = 0.04
    work_side: int = 256  # views are segmented at most this many pixels a side
    # without depth (colour and texture only) the stronger colour terms of the earlier,
    # colour-only segmenter do better (synth corpus: 0.58 vs 0.53 mean best-match IoU);
    # threshold 12 rather than 9: 13-21 % fewer parts per ground-truth part at the same or
    # a better best-match IoU on clean seeds 0, 3, 7 and photo seeds 0, 3, 7 (docs/segment.md)
    no_depth_threshold: float = 12.0
    no_depth_edge_weight: float = 0.6
    no_depth_texture_weight: float = 0.5
    no_depth_lightness_weight: float = 0.5
    no_depth_orient_weight: float = 0.0  # with threshold 9 the orientation cue over-splits JPEG noise
    # without depth, colour must also forgive shading and highlights (dichromatic_distance):
    # two regions whose mean colours differ by shading or by a highlight cost their hue
    # difference (degrees x hue_weight) plus chroma_weight x |log| of the ratio of saturation
    # (shading keeps it) or of chroma (a highlight keeps it), when that is below the Lab
    # distance; hue_weight 0 disables (the default with depth: there, a bookcase's boards of
    # one wood would merge; docs/segment.md)
    hue_weight: float = 0.0
    chroma_weight: float = 20.0
    chromatic_saturation: float = 0.06  # below it (both regions) hue is noise: Lab distance only
    no_depth_hue_weight: float = 0.6
    # a highlight region: at most highlight_area of the neighbour that holds highlight_share of
    # its outline, of that neighbour's hue (within highlight_hue_deg), or white and brighter
    # than a coloured neighbour (a white logo on a grey or black part stays), joins it
    # (colour-only, after grouping); highlight_share 0 disables (the default with depth)
    highlight_share: float = 0.0
    highlight_area: float = 0.05
    highlight_hue_deg: float = 20.0
    no_depth_highlight_share: float = 0.7
    # without depth a fragment has no geometric cue to stay apart, and light cuts photos into
    # more of them (a spoon mirroring its saucer, a lit saucer's halves, the blended rim of a
    # silhouette): 2.5 x the threshold (30 at threshold 12) rather than 1.7. scikit-image's
    # coffee cup as shipped 11 -> 8 parts, its nine variants (bench_real_photos.py) 9-12 ->
    # 7-9; the synth corpora without depth: 4-14 % fewer parts, best-match IoU -0.001 to
    # -0.012, material purity within 0.0013 (docs/segment.md, *Fragments without depth*)
    no_depth_fragment_cost: float = 2.5
    # grouping of repeated pieces (four legs, two arms: one physical part, one finish):
    # regions that do not touch are grouped when their appearance is nearly identical and
    # their size and shape are alike; 0 disables
    group_colour: float = 6.0  # max distance of mean (weighted) Lab
    group_texture: float = 3.0  # max difference of texture (std of weighted L)
    group_area_ratio: float = 2.5  # max ratio of the pieces' areas
    group_shape_ratio: float = 2.0  # max ratio of elongation and of width
    # (no cap on the pieces' area: the row test below keeps a shelf's boards apart, which a
    # 5 % cap, 30 % for slender pieces, did before; a sofa's two arms or a table's large legs
    # now group)
    group_min_pixels: int = 0  # smaller pieces (fragments) are not grouped
    group_angle_deg: float = 30.0  # elongated pieces (elongation > 2) must be this parallel
    # repeated pieces of one part stand at one height (legs, arms, a pot's handles, a shelf's
    # sides), while alike parts of one finish at other heights are parts of their own (a
    # chair's back posts above the seat and its legs below, the boards of a shelf): the
    # pieces' row extents (mean +- sqrt(3) std of their rows: upright views) must overlap by
    # this share of the shorter one (0: touch at least; 0.15 and 0.3 gave 0.000-0.004 more
    # best-match IoU but photo seed 7 1.50 parts per gt part); fragments (below fragment_area)
    # are exempt (with them in, every seed lost); < 0 disables
    group_row_overlap: float = 0.0

    def colour_only(self) -> "ClassicalConfig":
        return replace(self, threshold=self.no_depth_threshold, edge_weight=self.no_depth_edge_weight,
                       texture_weight=self.no_depth_texture_weight, lightness_weight=self.no_depth_lightness_weight,
                       orient_weight=self.no_depth_orient_weight, hue_weight=self.no_depth_hue_weight,
                       highlight_share=self.no_depth_highlight_share, fragment_cost=self.no_depth_fragment_cost)


def _weighted_lab(rgb: np.ndarray, lw: float) -> np.ndarray:
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    lab[..., 0] *= lw
    return lab


CHROMA_REFERENCE = 66.0  # L* + 16 at L* = 50


def region_colour(node: np.ndarray, lightness_weight: float) -> np.ndarray:
    """Per region (n, 3): mean weighted L and the shading-normalised mean chroma.

    Under a change of illumination a surface's XYZ is scaled; in CIE Lab's cube-root range
    a* and b* then scale exactly like L* + 16, so a* / (L* + 16) and b* / (L* + 16) stay
    put. The chroma is expressed at L* = 50 (x 66 / (L* + 16)), where it equals plain Lab,
    so a lit face and a shadowed face of one finish come out close, not only in hue."""
    area = np.maximum(node[:, 0], 1.0)
    mean = node[:, 1:4] / area[:, None]
    L = mean[:, 0] / max(lightness_weight, 1e-6)
    scale = CHROMA_REFERENCE / np.maximum(L + 16.0, 1.0)
    return np.concatenate([mean[:, :1], mean[:, 1:3] * scale[:, None]], 1)


def linear_rgb(rgb: np.ndarray) -> np.ndarray:
    """sRGB uint8 -> linear RGB (0..1), where light adds and shading scales."""
    x = rgb.astype(np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _chromatic(mean_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per mean linear colour: its chromatic part (the colour minus its grey, a vector in the
    plane normal to white), that part's length (chroma) and chroma / brightest channel
    (saturation)."""
    perp = mean_rgb - mean_rgb.mean(1, keepdims=True)
    chroma = np.linalg.norm(perp, axis=1)
    return perp, chroma, chroma / (mean_rgb.max(1) + 1e-6)


def _hue_degrees(perp: np.ndarray, chroma: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    cos = (perp[u] * perp[v]).sum(1) / np.maximum(chroma[u] * chroma[v], 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def dichromatic_distance(mean_rgb: np.ndarray, u: np.ndarray, v: np.ndarray, cfg: "ClassicalConfig") -> np.ndarray:
    """Colour distance of regions u and v (mean linear RGB) that forgives what light does to
    one finish (the dichromatic reflection model, white light): shading scales the colour,
    so hue and saturation stay; a highlight adds white, so hue and chroma stay. Hue
    difference x hue_weight + chroma_weight x the smaller |log| ratio of saturation or of
    chroma; inf where either region is nearly grey (its hue is noise)."""
    perp, chroma, sat = _chromatic(mean_rgb)
    shading = np.abs(np.log((sat[u] + 0.01) / (sat[v] + 0.01)))
    highlight = np.abs(np.log((chroma[u] + 0.02) / (chroma[v] + 0.02)))
    d = cfg.hue_weight * _hue_degrees(perp, chroma, u, v) + cfg.chroma_weight * np.minimum(shading, highlight)
    grey = (sat[u] <= cfg.chromatic_saturation) | (sat[v] <= cfg.chromatic_saturation)
    return np.where(grey, np.inf, d)


def texture_orientation(rgb: np.ndarray, window: int) -> np.ndarray:
    """Per pixel (h, w, 2): the dominant orientation of the local texture as a double-angle
    vector (cos 2t, sin 2t) scaled by its coherence (0 = isotropic .. 1 = one direction),
    from the structure tensor of lightness (Sobel, box filter). Averaging these vectors over
    a region keeps both the direction and how consistent it is."""
    L = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(L, cv2.CV_32F, 0, 1, ksize=3)
    k = (window, window)
    jxx = cv2.boxFilter(gx * gx, -1, k)
    jyy = cv2.boxFilter(gy * gy, -1, k)
    jxy = cv2.boxFilter(gx * gy, -1, k)
    tr = jxx + jyy + 1e-3
    return np.dstack([(jxx - jyy) / tr, 2 * jxy / tr])


def edge_strength(lab: np.ndarray, fg: np.ndarray) -> np.ndarray:
    """Colour gradient magnitude (Sobel, /4 ~ Lab units per pixel) of the foreground alone:
    background pixels first take the colour of the nearest foreground pixel, so the
    silhouette, which is no part boundary, adds no edge cost to the 1-2 pixel wide
    superpixels along it (thin legs and rims were kept apart by it)."""
    if fg.any() and not fg.all():
        lab = lab.reshape(-1, lab.shape[2])[nearest_pixel(fg)]
    gx = cv2.Sobel(lab, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(lab, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt((gx ** 2 + gy ** 2).sum(-1)) / 4.0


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
    seeded = np.zeros(k, bool)
    seeded[cc[ys, xs]] = True
    nxt = len(ys) + 1
    for c in np.flatnonzero(~seeded[1:]) + 1:
        yy, xx = np.nonzero(cc == c)
        markers[yy[len(yy) // 2], xx[len(xx) // 2]] = nxt
        nxt += 1
    bg_id = nxt
    markers[~fg] = bg_id
    cv2.watershed(cv2.cvtColor(rgb_smooth, cv2.COLOR_RGB2BGR), markers)
    markers[(markers == bg_id) | (markers < 0)] = 0
    markers[~fg] = 0
    return fill_nearest(markers, fg & (markers == 0))


def cut_superpixels(sp: np.ndarray, fg: np.ndarray, cut: np.ndarray) -> np.ndarray:
    """Split every superpixel along `cut` pixels (True = on a depth jump or crease):
    ids become (superpixel, connected component of the uncut foreground) pairs; cut
    pixels take the nearest region."""
    free = fg & ~cut
    k, cc = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    key = sp.astype(np.int64) * (k + 1) + cc
    key[~free] = 0
    uniq, inv = np.unique(key, return_inverse=True)
    labels = inv.reshape(sp.shape).astype(np.int32)
    if uniq[0] != 0:
        labels += 1
    labels[~free] = 0
    return fill_nearest(labels, fg & ~free)


def _pairs(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label of both pixels of every horizontal, then vertical, 4-neighbour pair."""
    a = np.concatenate([labels[:, :-1].ravel(), labels[:-1, :].ravel()]).astype(np.int64)
    b = np.concatenate([labels[:, 1:].ravel(), labels[1:, :].ravel()]).astype(np.int64)
    return a, b


def _cheapest_edge(u: np.ndarray, v: np.ndarray, cost: np.ndarray, n: int) -> np.ndarray:
    """Per region id (< n): the index of its cheapest edge (u[i], v[i]), ties to the lower
    index; -1 for a region without edges."""
    ends = np.concatenate([u, v])
    eidx = np.concatenate([np.arange(len(cost))] * 2)
    order = np.lexsort((eidx, np.concatenate([cost, cost]), ends))
    first = np.ones(len(order), bool)
    first[1:] = ends[order][1:] != ends[order][:-1]
    best = np.full(n, -1)
    best[ends[order][first]] = eidx[order][first]
    return best


def _find(parent: np.ndarray, x: int) -> int:
    """Union-find root of x (path halving); parent[i] == i at a root."""
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return int(x)


def _roots(parent: np.ndarray) -> np.ndarray:
    """Every id's union-find root, by pointer jumping over the whole array at once."""
    while True:
        nxt = parent[parent]
        if (nxt == parent).all():
            return nxt
        parent = nxt


class _Graph:
    """Region adjacency graph of superpixels; merging is vectorised (see merge_all)."""

    def __init__(self, labels: np.ndarray, lab: np.ndarray, edge: np.ndarray,
                 cues: PairCues | None, cfg: ClassicalConfig, orient: np.ndarray | None = None,
                 linear: np.ndarray | None = None):
        n = int(labels.max()) + 1
        flat = labels.ravel()
        self.n = n
        L = lab[..., 0].ravel().astype(np.float64)
        # per superpixel: area, sum of L, a, b, sum of L^2, sums of the texture orientation
        # vector, then (dichromatic distance only) sums of linear R, G, B (additive, so
        # regions keep exact stats)
        if orient is None:
            orient = np.zeros(labels.shape + (2,), np.float32)
        extra = [] if linear is None else [np.bincount(flat, linear[..., c].ravel(), n) for c in range(3)]
        self.node = np.stack([np.bincount(flat, minlength=n).astype(np.float64)]
                             + [np.bincount(flat, lab[..., c].ravel(), n) for c in range(3)]
                             + [np.bincount(flat, L * L, n)]
                             + [np.bincount(flat, orient[..., c].ravel(), n) for c in range(2)] + extra, 1)
        a, b = _pairs(labels)
        e = np.concatenate([np.maximum(edge[:, :-1], edge[:, 1:]).ravel(),
                            np.maximum(edge[:-1, :], edge[1:, :]).ravel()]).astype(np.float64)
        feats = [np.ones_like(e), e]
        if cues is not None:
            feats += [cues.flat("jump"), cues.flat("concave"), cues.flat("convex")]
        else:
            feats += [np.zeros_like(e)] * 3
        keep = (a != b) & (a > 0) & (b > 0)
        a, b = a[keep], b[keep]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        uniq, inv = np.unique(lo * n + hi, return_inverse=True)
        # per superpixel adjacency: pixel pairs, then sums of colour edge, depth jump,
        # concave and convex crease strength along the shared boundary
        self.ea, self.eb = uniq // n, uniq % n
        self.estat = np.stack([np.bincount(inv, f[keep], len(uniq)) for f in feats], 1)
        self.cfg = cfg
        self.w = np.array([0.0, cfg.edge_weight, cfg.depth_weight, cfg.concave_weight, cfg.convex_weight])
        self.rep = np.arange(n)

    def regions(self):
        """Current region stats (indexed by representative id) and region edges with costs."""
        n, rep = self.n, self.rep
        node = np.stack([np.bincount(rep, self.node[:, c], n) for c in range(self.node.shape[1])], 1)
        ra, rb = rep[self.ea], rep[self.eb]
        keep = ra != rb
        lo, hi = np.minimum(ra, rb)[keep], np.maximum(ra, rb)[keep]
        uniq, inv = np.unique(lo * n + hi, return_inverse=True)
        stat = np.stack([np.bincount(inv, self.estat[keep, c], len(uniq)) for c in range(self.estat.shape[1])], 1)
        u, v = uniq // n, uniq % n
        return node, u, v, self._cost(node, u, v, stat)

    def _cost(self, node, u, v, stat):
        boundary = (stat @ self.w) / np.maximum(stat[:, 0], 1.0)
        return boundary + self._appearance_cost(node, u, v)

    def merge_all(self, threshold: float) -> np.ndarray:
        """Rounds of merging every pair of regions that are each other's cheapest neighbour
        and cost less than the threshold (the pairs greedy cheapest-first merging takes
        first), until no pair is left; returns the representative of every superpixel."""
        for _ in range(10 * self.n):
            node, u, v, cost = self.regions()
            if not len(cost) or cost.min() > threshold:
                break
            best = _cheapest_edge(u, v, cost, self.n)
            mutual = (best[u] == np.arange(len(cost))) & (best[v] == np.arange(len(cost))) & (cost <= threshold)
            if not mutual.any():
                break
            lut = np.arange(self.n)
            lut[v[mutual]] = u[mutual]
            self.rep = lut[self.rep]
        self._final = self.regions()
        return self.rep

    def absorb_small(self, min_pixels: float, max_cost: float = np.inf) -> np.ndarray:
        """Merge every region smaller than min_pixels into its cheapest neighbour when that
        costs at most max_cost (rounds until none is left): fragments join the region they
        look most like, not the one they share the longest boundary with."""
        for _ in range(50):
            node, u, v, cost = self._final
            area = node[:, 0]
            small = (area > 0) & (area < min_pixels)
            if not small.any() or not len(cost):
                break
            best = _cheapest_edge(u, v, cost, self.n)
            ok = best >= 0
            ok[ok] &= cost[best[ok]] <= max_cost
            src = np.flatnonzero(small & ok)
            if not len(src):
                break
            e = best[src]
            ids = np.arange(self.n)
            lut = ids.copy()
            lut[src] = np.where(u[e] == src, v[e], u[e])
            # two small regions choosing each other: the smaller id stays, the other joins it
            mutual = (lut[lut] == ids) & (lut != ids) & (lut > ids)
            lut[mutual] = ids[mutual]
            for _ in range(64):  # follow chains (a small region joining one that joins another)
                nxt = lut[lut]
                if (nxt == lut).all():
                    break
                lut = nxt
            self.rep = lut[self.rep]
            self._final = self.regions()
        return self.rep

    def join_fragment_clusters(self, max_pixels: float, max_cost: float, max_cluster: float) -> np.ndarray:
        """Merge neighbouring regions both smaller than max_pixels whose merge costs at most
        max_cost, cheapest pair first, while the merged region stays within max_cluster
        pixels (so alike fragments cannot chain across an object)."""
        node, u, v, cost = self._final
        area = node[:, 0].copy()
        small = (area > 0) & (area < max_pixels)
        pairs = np.flatnonzero(small[u] & small[v] & (cost <= max_cost))
        if not len(pairs):
            return self.rep
        parent = np.arange(self.n)
        for e in pairs[np.argsort(cost[pairs], kind="stable")].tolist():
            ra, rb = _find(parent, int(u[e])), _find(parent, int(v[e]))
            if ra != rb and area[ra] + area[rb] <= max_cluster:
                keep, gone = min(ra, rb), max(ra, rb)
                parent[gone] = keep
                area[keep] += area[gone]
        self.rep = _roots(parent)[self.rep]
        self._final = self.regions()
        return self.rep

    def _appearance_cost(self, node, u, v):
        """The region terms of the merge cost (colour, texture, orientation) without the
        boundary terms."""
        cfg = self.cfg
        area = np.maximum(node[:, 0], 1.0)
        mean = node[:, 1:4] / area[:, None]
        std = np.sqrt(np.maximum(node[:, 4] / area - mean[:, 0] ** 2, 0.0))
        colour = region_colour(node, cfg.lightness_weight)
        orient = node[:, 5:7] / area[:, None]
        small = np.minimum(area[u], area[v])
        trust = small / (small + cfg.orient_area) if cfg.orient_area > 0 else 1.0
        distance = np.linalg.norm(colour[u] - colour[v], axis=1)
        if cfg.hue_weight > 0 and node.shape[1] > 7:
            distance = np.minimum(distance, dichromatic_distance(node[:, 7:10] / area[:, None], u, v, cfg))
        return (cfg.colour_weight * distance
                + cfg.texture_weight * np.abs(std[u] - std[v])
                + cfg.orient_weight * trust * np.linalg.norm(orient[u] - orient[v], axis=1))

    def group_repeated(self, sp: np.ndarray) -> np.ndarray:
        """Group regions that do not touch but look alike (mean colour, texture) and have
        alike size and shape (area, elongation, width from second moments): the repeated
        pieces of one part. Union-find over the qualifying pairs; returns the new rep."""
        cfg = self.cfg
        node, u, v, _ = self._final
        roots = np.flatnonzero(node[:, 0] > 0)
        roots = roots[roots > 0]
        if cfg.group_colour <= 0 or len(roots) < 2:
            return self.rep
        h, w = sp.shape
        lab_root = self.rep[sp].ravel()
        ys, xs = np.mgrid[0:h, 0:w]
        xs, ys = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
        n = self.n
        m = [np.bincount(lab_root, wt, n) for wt in (xs, ys, xs * xs, ys * ys, xs * ys)]
        area = np.maximum(node[:, 0], 1.0)
        mx, my = m[0] / area, m[1] / area
        cxx, cyy, cxy = m[2] / area - mx ** 2, m[3] / area - my ** 2, m[4] / area - mx * my
        tr, det = cxx + cyy, cxx * cyy - cxy ** 2
        disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
        l2 = np.maximum(tr / 2 - disc, 1.0 / 12)
        l1 = np.maximum(tr / 2 + disc, l2)
        elong = np.sqrt(l1 / l2)
        theta = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # major axis direction
        width = np.sqrt(12 * l2)
        mean = node[:, 1:4] / area[:, None]
        std = np.sqrt(np.maximum(node[:, 4] / area - mean[:, 0] ** 2, 0.0))
        total = float(area[roots].sum())
        r = roots[area[roots] >= cfg.group_min_pixels]
        if len(r) < 2:
            return self.rep
        i, j = np.triu_indices(len(r), 1)
        a, b = r[i], r[j]
        ok = ((np.linalg.norm(mean[a] - mean[b], axis=1) <= cfg.group_colour)
              & (np.abs(std[a] - std[b]) <= cfg.group_texture)
              & (np.maximum(area[a], area[b]) <= cfg.group_area_ratio * np.minimum(area[a], area[b]))
              & (np.abs(np.log(elong[a] / elong[b])) <= np.log(cfg.group_shape_ratio))
              & (np.abs(np.log(width[a] / width[b])) <= np.log(cfg.group_shape_ratio)))
        dth = np.abs(np.angle(np.exp(2j * (theta[a] - theta[b])))) / 2  # 0..pi/2
        ok &= (np.minimum(elong[a], elong[b]) < 2) | (dth <= np.radians(cfg.group_angle_deg))
        if cfg.group_row_overlap >= 0:
            half = np.sqrt(3 * np.maximum(cyy, 0.0))  # half the row extent of a uniform spread
            overlap = np.minimum(my[a] + half[a], my[b] + half[b]) - np.maximum(my[a] - half[a], my[b] - half[b])
            ok &= overlap >= cfg.group_row_overlap * 2 * np.minimum(half[a], half[b])
        # fragments (both below fragment_area) that look alike group whatever their shapes:
        # the arcs of a ring cut apart by an occluding part (a planter's saucer), a part's
        # shaded pieces; a small part of its own look differs in colour or texture
        tiny = (area[a] <= cfg.fragment_area * total) & (area[b] <= cfg.fragment_area * total)
        ok |= tiny & (np.linalg.norm(mean[a] - mean[b], axis=1) <= cfg.group_colour) \
            & (np.abs(std[a] - std[b]) <= cfg.group_texture)
        adj = set(zip(np.minimum(u, v).tolist(), np.maximum(u, v).tolist()))
        parent = np.arange(n)
        for x, y in zip(a[ok].tolist(), b[ok].tolist()):
            if (min(x, y), max(x, y)) in adj:
                continue
            rx, ry = _find(parent, x), _find(parent, y)
            if rx != ry:
                parent[max(rx, ry)] = min(rx, ry)
        self.rep = _roots(parent)[self.rep]
        return self.rep

    def absorb_highlights(self, sp: np.ndarray) -> np.ndarray:
        """Regions (after grouping) that are small beside the neighbour holding most of their
        outline and are of its hue, or white and brighter than it while it is coloured, join
        it: a highlight on a glossy part, which the merging keeps apart by its lightness and
        saturation (a grey part gives no hue to tell a highlight from a white label). Rounds
        until none is left; needs the linear RGB sums (returns rep unchanged without them)."""
        cfg = self.cfg
        if cfg.highlight_share <= 0 or self.node.shape[1] <= 7:
            return self.rep
        for _ in range(20):
            labels = np.where(sp > 0, self.rep[sp], 0)
            n = self.n
            flat = labels.ravel()
            area = np.bincount(flat, minlength=n).astype(np.float64)
            rgb = np.stack([np.bincount(self.rep, self.node[:, 7 + c], n) for c in range(3)], 1)
            mean = rgb / np.maximum(area, 1.0)[:, None]
            perp, chroma, sat = _chromatic(mean)
            a, b = _pairs(labels)
            cross = a != b
            a, b = a[cross], b[cross]
            key, count = np.unique(np.concatenate([a * n + b, b * n + a]), return_counts=True)
            ka, kb = key // n, key % n  # every side of each boundary, background (0) included
            outline = np.bincount(ka, count, n)
            order = np.lexsort((-count, ka))
            first = np.ones(len(order), bool)
            first[1:] = ka[order][1:] != ka[order][:-1]
            src, dst, shared = ka[order][first], kb[order][first], count[order][first]
            ok = (src > 0) & (dst > 0) & (shared >= cfg.highlight_share * outline[src]) \
                & (area[src] <= cfg.highlight_area * area[dst]) & (area[src] < area[dst])
            src, dst = src[ok], dst[ok]
            same_hue = (sat[src] > cfg.chromatic_saturation) & (sat[dst] > cfg.chromatic_saturation) \
                & (_hue_degrees(perp, chroma, src, dst) <= cfg.highlight_hue_deg)
            white = (sat[src] <= cfg.chromatic_saturation) & (sat[dst] > cfg.chromatic_saturation) \
                & (mean[src].min(1) > mean[dst].max(1))
            take = same_hue | white
            if not take.any():
                break
            lut = np.arange(n)
            lut[src[take]] = dst[take]
            # a highlight joining a region that joins another: each joins a larger one, so
            # the chains end
            self.rep = _roots(lut)[self.rep]
        return self.rep

    def scores(self, root: np.ndarray) -> dict[int, float]:
        """Per final region: how clearly it stands apart (cheapest neighbour cost / 2 thresholds)."""
        _, u, v, cost = self._final
        cheapest = np.full(self.n, np.inf)
        np.minimum.at(cheapest, u, cost)
        np.minimum.at(cheapest, v, cost)
        t2 = 2 * self.cfg.threshold
        return {int(r): float(min(1.0, (cheapest[r] if np.isfinite(cheapest[r]) else t2) / t2))
                for r in np.unique(root[1:])}


def _downscale(rgb, fg, depth, K, side):
    h, w = fg.shape
    scale = min(1.0, side / max(h, w))
    if scale >= 1.0:
        return rgb, fg, depth, K, 1.0
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    sx, sy = size[0] / w, size[1] / h
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    fg = cv2.resize(fg.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    if depth is not None:
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
    if K is not None:  # pixel centres at integer coordinates: u' = (u + 0.5) s - 0.5
        K = np.array(K, np.float64).copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return rgb, fg, depth, K, scale


def segment_classical(rgb: np.ndarray, fg: np.ndarray, depth: np.ndarray | None = None,
                      cfg: ClassicalConfig = ClassicalConfig(), K=None) -> tuple[np.ndarray, dict[int, float]]:
    """Raw part labels (0 outside fg) and a score per label. `depth` (metres, 0 = unknown)
    and the intrinsics `K` (3x3, pixels of this view) enable the geometric cues."""
    h, w = fg.shape
    rgb_s, fg_s, depth_s, K_s, scale = _downscale(rgb, fg.astype(bool), depth, K, cfg.work_side)
    cues = None
    if depth_s is not None and (depth_s[fg_s] > 0).any():
        cues = pair_cues(depth_s.astype(np.float32), fg_s, K_s, cfg.crease_deg)
    else:
        cfg = cfg.colour_only()
    smooth = cv2.bilateralFilter(np.ascontiguousarray(rgb_s), 5, 25, 5)
    lab = _weighted_lab(smooth, cfg.lightness_weight)
    edge = edge_strength(lab, fg_s)
    sp = superpixels(smooth, fg_s, cfg.superpixels)
    if cues is not None:
        sp = cut_superpixels(sp, fg_s, cues.cut)
    orient = texture_orientation(rgb_s, cfg.orient_window) if cfg.orient_weight else None
    linear = linear_rgb(rgb_s) if cfg.hue_weight > 0 or cfg.highlight_share > 0 else None
    graph = _Graph(sp, lab, edge, cues, cfg, orient, linear)
    root = graph.merge_all(cfg.threshold)
    if cfg.absorb_area > 0:
        root = graph.absorb_small(max(cfg.absorb_area * float(fg_s.sum()), 4.0))
    if cfg.fragment_area > 0:
        root = graph.absorb_small(cfg.fragment_area * float(fg_s.sum()), cfg.fragment_cost * cfg.threshold)
        if cfg.fragment_cluster_cost > 0:
            root = graph.join_fragment_clusters(cfg.fragment_area * float(fg_s.sum()),
                                                cfg.fragment_cluster_cost * cfg.threshold,
                                                cfg.fragment_cluster_area * float(fg_s.sum()))
    scores = graph.scores(root)
    root = graph.group_repeated(sp)
    root = graph.absorb_highlights(sp)
    labels = root[sp].astype(np.int32)
    labels[sp == 0] = 0
    if scale < 1.0:
        labels = cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)
        labels[~fg] = 0
        labels = fill_nearest(labels, fg & (labels == 0))
    return labels, scores
