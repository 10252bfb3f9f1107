"""The object's foreground: the ingest mask when the view has one, else estimated.

`estimate_foreground` picks the first prior that holds, weight-free:

1. depth that covers the object only (renders: 0 = background) is the mask;
2. scene depth (an RGB-D view: the floor, walls and other objects have depth too): the
   floor plane is fitted robustly and removed, what is left is cut along depth jumps, and
   the piece that best fills the image centre, with the pieces touching it in 3-D, is
   the object (other objects on the floor stand apart; a piece in front of it is an
   occluder when it stands on the floor itself or lies far in front; one behind it that
   stands on the floor is another object unless it stands under the object's footprint
   on the floor, as a table's rear legs do); when the object's views have poses that look
   at one point (an orbit: geometry.look_at_point), the chosen set must come within 10 %
   of that point's distance of the piece nearest to it in 3-D, so an occluder in front or
   a post behind that fills the image centre better is not taken for the object;
3. a light, near-uniform (possibly graded) backdrop: its colour is fitted per channel as a
   plane a + b x + c y to the image border (robustly, two passes), pixels far from it in
   Lab are object candidates, backdrop-like regions connected to the border are
   background, morphology and hole filling give one clean mask;
4. any other background (a photo on a table, a floor, a room): GrabCut (OpenCV), seeded
   with the image border as background and a saliency prior (distance of each pixel's
   colour from the border's colours, weighted towards the image centre) as probable
   object, on a copy of at most 256 px a side; the component that best fills the centre
   is kept.
"""
from __future__ import annotations

import cv2
import numpy as np

from physlabel.errors import ItemError
from physlabel.segment.geometry import backproject, intrinsics

MASK_HINT = ("give the object's mask as the image's alpha channel (RGBA) or as masks/<view>.png "
             "beside the images (docs/layouts.md)")
# the border's residual (Lab units) below which the backdrop counts as uniform (prior 3)
UNIFORM_RESIDUAL = 6.0
WORK_SIDE = 256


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


def _border(h: int, w: int, width: int) -> np.ndarray:
    ring = np.zeros((h, w), bool)
    b = max(1, min(width, min(h, w) // 8))
    ring[:b], ring[-b:], ring[:, :b], ring[:, -b:] = True, True, True, True
    return ring


def _centre_weight(h: int, w: int, sigma: float = 0.3) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.exp(-(((x - (w - 1) / 2) / w) ** 2 + ((y - (h - 1) / 2) / h) ** 2) / (2 * sigma ** 2))


def _central_component(mask: np.ndarray, min_share: float = 0.01) -> np.ndarray:
    """The connected component that best fills the image centre (centre-weighted area),
    with components of at least `min_share` of its area whose centre weight is as high."""
    k, cc, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if k <= 1:
        return np.zeros(mask.shape, bool)
    weight = np.bincount(cc.ravel(), _centre_weight(*mask.shape).ravel(), k)[1:]
    best = int(np.argmax(weight)) + 1
    return cc == best


def _clean(fg: np.ndarray, fill: bool = True, smooth: bool = True) -> np.ndarray:
    """Open/close (unless not `smooth`), drop specks below 1 % of the largest component,
    fill holes."""
    h, w = fg.shape
    fg = fg.astype(np.uint8)
    if smooth:
        r = max(1, min(h, w) // 128)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, kernel)
        fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, kernel)
    k, cc, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if k <= 1:
        return np.zeros((h, w), bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    good = np.flatnonzero(areas >= max(0.01 * areas.max(), 16)) + 1
    out = np.isin(cc, good)
    return fill_holes(out) if fill else out


# ----------------------------------------------------------------------------- backdrop
def backdrop_foreground(rgb: np.ndarray, *, threshold: float = 12.0, border: int = 4) -> tuple[np.ndarray, float]:
    """(mask, border residual): prior 3, a light near-uniform backdrop fitted to the border.
    ItemError when the border holds too little backdrop to fit."""
    h, w = rgb.shape[:2]
    lab = _lab(rgb)
    ring = _border(h, w, border)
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
            raise ItemError("no uniform background to estimate the foreground from")
    gy, gx = np.mgrid[0:h, 0:w]
    bg_model = coef[0] + coef[1] * (gx / w)[..., None] + coef[2] * (gy / h)[..., None]
    diff = lab - bg_model.astype(np.float32)
    diff[..., 0] *= 0.7  # soft shadows on the backdrop are darker, not another colour
    dist = np.sqrt((diff ** 2).sum(-1))
    residual = float(np.median(res[keep]))
    thr = max(threshold, 4 * residual * 1.5)
    similar = cv2.medianBlur((dist < thr).astype(np.uint8), 3)
    # background: backdrop-like pixels connected to the border
    k, cc = cv2.connectedComponents(similar, connectivity=4)
    border_ids = np.unique(np.concatenate([cc[0], cc[-1], cc[:, 0], cc[:, -1]]))
    bg = np.isin(cc, border_ids[border_ids > 0]) & (similar > 0)
    return _clean(~bg), residual


# ----------------------------------------------------------------------------- depth
def _fit_floor(P: np.ndarray, valid: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float, float] | None:
    """RANSAC plane (unit normal n towards the camera, offset d: n.p + d = height, and the
    inliers' median distance from it) through the lower half of the view, where the floor
    or table is."""
    h = valid.shape[0]
    lower = valid.copy()
    lower[: h // 2] = False
    pts = P[lower]
    if len(pts) < 50:
        return None
    pts = pts[rng.choice(len(pts), min(len(pts), 3000), replace=False)]
    tol = 0.004 * float(np.median(pts[:, 2]))
    best, best_in = None, 0
    for _ in range(150):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        d = -float(n @ a)
        inl = int((np.abs(pts @ n + d) < tol).sum())
        if inl > best_in:
            best, best_in = (n, d), inl
    if best is None or best_in < 0.2 * len(pts):
        return None
    n, d = best
    inl = pts[np.abs(pts @ n + d) < tol]  # least-squares refit on the inliers
    centre = inl.mean(0)
    n = np.linalg.eigh(np.cov((inl - centre).T))[1][:, 0]  # smallest spread
    d = -float(n @ centre)
    if d < 0:  # the camera (origin) is above the floor: height = n.p + d > 0 there
        n, d = -n, -d
    return n, d, float(np.median(np.abs(inl @ n + d)))


JUMP = 0.03  # a step of more than this share of the nearer depth between neighbours is a jump ...
SLOPE_TOLERANCE = 0.01  # ... unless it continues the step before or after it within this share of the depth
SLOPE_MAX = 0.10  # ... and is at most this share: larger even steps are an occluding edge smoothed over


def _jump_cut(depth: np.ndarray) -> np.ndarray:
    """The far pixel of every 4-neighbour pair across a depth jump: pieces at different
    depths come apart, while a thin near structure (a lamp's stem, a chair leg in front of
    the wall) keeps all of its pixels. A step that continues the step before or after it
    (three pixels with depth, steps within SLOPE_TOLERANCE of the middle pixel's depth) is
    no jump when it is at most SLOPE_MAX: a face seen at a grazing angle (a sofa's side, a
    few pixels wide) changes depth by more than JUMP a pixel, but evenly, where an occluding
    edge steps once (photo corpus: that face was cut to nothing, out of the foreground; the
    foreground IoU rose by 0.003-0.009 on five seeds). Depth upsampled with linear
    interpolation turns an occluding edge into even steps too, larger ones."""
    cut = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        a = np.moveaxis(depth, axis, 0)
        step = a[1:] - a[:-1]  # step[i]: pixels i, i + 1
        near = np.minimum(a[1:], a[:-1])
        jump = np.abs(step) > JUMP * near
        # steps i and i + 1 continue each other: pixels i .. i + 2 have depth, the steps
        # differ by at most SLOPE_TOLERANCE of the middle one's, and neither is large
        mid = a[1:-1]
        even = ((np.abs(step[1:] - step[:-1]) <= SLOPE_TOLERANCE * mid) & (a[:-2] > 0) & (mid > 0) & (a[2:] > 0)
                & (np.abs(step[1:]) <= SLOPE_MAX * mid) & (np.abs(step[:-1]) <= SLOPE_MAX * mid))
        jump[1:] &= ~even  # the step continues the one before it
        jump[:-1] &= ~even  # ... or the one after it
        c = np.moveaxis(cut, axis, 0)
        c[1:] |= jump & (a[1:] > a[:-1])
        c[:-1] |= jump & (a[:-1] >= a[1:])
    return cut


def depth_foreground(depth: np.ndarray, K=None, seed: int = 0, target: np.ndarray | None = None) -> np.ndarray | None:
    """Prior 2 (scene depth): the object standing on the fitted floor, cut from other
    objects and walls by depth jumps. None when no floor is found. `target`: the point the
    object's cameras look at, in this view's camera frame (geometry.look_at_point), if known."""
    valid = depth > 0
    P = backproject(depth.astype(np.float64), K)
    floor = _fit_floor(P, valid, np.random.default_rng(seed))
    if floor is None:
        return None
    n, d, residual = floor
    height = P @ n + d
    # what lies this close to the floor plane is floor: 0.15 % of the depth (exact depth
    # keeps coasters and pads a few mm thick), more where the fit shows noisy depth
    floor_tol = np.maximum(0.0015 * depth, 4 * residual)
    above = valid & (height > floor_tol)
    cut = _jump_cut(depth)
    k, cc = cv2.connectedComponents((above & ~cut).astype(np.uint8), connectivity=4)
    if k <= 1:
        return None
    hgt, wid = depth.shape
    centre = _centre_weight(hgt, wid, 0.2).ravel()
    weight = np.bincount(cc.ravel(), centre, k)
    weight[0] = 0
    # pieces that reach the image border a lot are walls or the room, not the object
    ring = _border(hgt, wid, 2)
    room = np.bincount(cc[ring], minlength=k) > 0.05 * ring.sum()
    if (weight * ~room).max() > 0:
        weight[room] = 0
    if weight.max() <= 0:
        return None
    # The object's other pieces lie behind depth jumps of its own (an arm in front of a
    # seat, a stem under a shade, a mug's inside): they touch it in the image and are not
    # in front of all of it, as another object in front of it (an occluder) is, unless they
    # do not stand on the floor and end within 70 % of its depth range in front of it (a
    # floor lamp's shade is nearer than all of its stem and base; an occluder stands on the
    # floor, the handlebar of a motorcycle is far in front of the shelves behind it); a
    # piece behind it that stands on the floor itself is another object behind it.
    live = [c for c in range(1, k) if weight[c] > 0]
    zlo = {c: np.percentile(depth[cc == c], (2, 98)) for c in live}
    # standing on the floor: pixels within 3 floor tolerances or 2 pixel footprints of it
    # (at low resolution the contact row of a box on the floor is a pixel high)
    footprint = depth / min(intrinsics(K, depth.shape)[:2])
    low = valid & (height <= np.maximum(3 * floor_tol, 2 * footprint))
    grounded = set(np.flatnonzero(np.bincount(cc[low], minlength=k) >= 3).tolist())
    box = np.ones((7, 7), np.uint8)
    # floor-plane coordinates of every point (two axes in the plane): what stands under
    # the object (a table's or stool's rear legs) lies inside its footprint, another
    # object behind it outside
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    plane = np.stack([P @ e1, P @ np.cross(n, e1)], -1)

    def under(body: np.ndarray, c: int) -> bool:
        """Half of piece c's points project (along the floor normal) into the body's
        footprint on the floor (its convex hull, grown by 5 % of its size)."""
        pts = plane[body & valid]
        if len(pts) < 3:
            return False
        lo, span = pts.min(0), max(float(np.ptp(pts, 0).max()), 1e-9)
        scale = 1000.0 / span
        hull = cv2.convexHull(((pts - lo) * scale).astype(np.float32))
        q = (plane[(cc == c) & valid] - lo) * scale
        if len(q) > 400:
            q = q[:: len(q) // 400]
        inside = [cv2.pointPolygonTest(hull, (float(x), float(y)), True) >= -50.0 for x, y in q]
        return float(np.mean(inside)) >= 0.5 if inside else False

    # distance of every point to the point the cameras look at (None: not known)
    to_target = np.linalg.norm(P - np.asarray(target, np.float32), axis=-1) if target is not None else None

    def within_reach(c: int, reach: float) -> bool:
        """Piece c lies no farther from the target than `reach`, the body's own farthest
        points (a mug's handle behind its body, seen beside it)."""
        return float(np.percentile(to_target[cc == c], 98)) <= reach

    def grow(seed: int, around_target: bool = False) -> set[int]:
        chosen = {seed}
        for _ in range(6):
            body = np.isin(cc, list(chosen))
            z0, zmid, z1 = np.percentile(depth[body], (1, 50, 99))
            beside = set(np.unique(cc[(cv2.dilate(body.astype(np.uint8), box) > 0) & ~body]).tolist())
            reach = float(np.percentile(to_target[body], 99)) if around_target else 0.0
            add = {c for c in live if c in beside and c not in chosen
                   and (zlo[c][1] >= z0 or c not in grounded and zlo[c][1] >= z0 - 0.7 * (z1 - z0))
                   and (zlo[c][0] <= z1 + 0.3 * (z1 - z0) or around_target and c not in grounded and within_reach(c, reach))
                   and not (zlo[c][0] >= zmid and c in grounded and not under(body, c))}
            if not add:
                break
            chosen |= add
        return chosen

    # the object is the grown set that fills the centre best, from one of the best seeds
    # (a thin floor lamp's shade weighs less than a post behind it, the whole lamp more)
    seeds = [int(c) for c in np.argsort(-weight)[:3] if weight[c] > 0]
    grown = [grow(c) for c in seeds]
    if target is not None:
        # the cameras of a capture look at the object, so it comes nearest to that point in
        # 3-D, which the image centre cannot tell from an occluder in front or a post
        # behind: only grown sets within 10 % of the target's distance of the nearest piece
        # count, that piece's own among them (pieces under 0.1 % of the view are depth noise)
        near = np.full(k, np.inf)
        np.minimum.at(near, cc.ravel(), to_target.ravel())
        big = np.bincount(cc.ravel(), minlength=k) >= max(4, 0.001 * cc.size)
        near[~big | (weight <= 0)] = np.inf
        if np.isfinite(near).any():
            # grown from the piece nearest the target, a piece behind the body that does not
            # stand on the floor joins when it lies within the body's reach from the target
            # (photo corpus: two views of a mug kept their handle; a set grown from an
            # occluder in front would reach everything, so only this set does)
            grown.append(grow(int(np.argmin(near)), around_target=True))
            reach = float(near.min()) + 0.1 * float(np.linalg.norm(target))
            grown = [g for g in grown if near[list(g)].min() <= reach]
    chosen = max(grown, key=lambda g: float(weight[list(g)].sum()))
    fg = np.isin(cc, list(chosen))
    # pixels on the cut lines join the object when their depth continues a neighbour's in it
    box = np.ones((3, 3), np.uint8)
    z = depth.astype(np.float32)
    for _ in range(2):
        lo = cv2.erode(np.where(fg, z, np.float32(1e9)), box)
        hi = cv2.dilate(np.where(fg, z, np.float32(0)), box)
        fg |= cut & above & (z <= hi * 1.03) & (z >= lo / 1.03)
    return _clean(fg, fill=False, smooth=False)


# ----------------------------------------------------------------------------- GrabCut
def grabcut_foreground(rgb: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Prior 4: GrabCut seeded with the border as background and a colour saliency prior."""
    # k-means++ here and GrabCut's colour models draw from OpenCV's per-thread RNG: without a
    # fixed seed the same photo got another mask depending on what the thread had done before
    cv2.setRNGSeed(0)
    h, w = rgb.shape[:2]
    s = min(1.0, WORK_SIDE / max(h, w))
    small = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else rgb
    sh, sw = small.shape[:2]
    lab = _lab(cv2.GaussianBlur(small, (0, 0), 1.0))
    ring = _border(sh, sw, max(2, round(0.04 * min(sh, sw))))
    border = lab[ring]
    k = min(8, len(border))
    _, _, centres = cv2.kmeans(border.astype(np.float32), k, None,
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5), 2, cv2.KMEANS_PP_CENTERS)
    flat = lab.reshape(-1, 3)
    dist = np.min(np.linalg.norm(flat[:, None, :] - centres[None, :, :], axis=2), axis=1).reshape(sh, sw)
    dist = cv2.GaussianBlur(dist, (0, 0), 2.0)
    sal = dist * _centre_weight(sh, sw, 0.28)
    thr = max(float(np.percentile(sal[ring], 99)), 0.5 * float(sal.max()) if sal.max() > 0 else 0)
    otsu, _ = cv2.threshold(np.clip(sal / max(sal.max(), 1e-6) * 255, 0, 255).astype(np.uint8), 0, 255,
                            cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    thr = min(thr, otsu / 255 * sal.max())
    mask = np.full((sh, sw), cv2.GC_PR_BGD, np.uint8)
    mask[sal > thr] = cv2.GC_PR_FGD
    mask[ring] = cv2.GC_BGD
    if not (mask == cv2.GC_PR_FGD).any():
        return np.zeros((h, w), bool)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(np.ascontiguousarray(small[..., ::-1]), mask, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    fg = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    fg = _central_component(_clean(fg))
    if s < 1:
        fg = cv2.resize(fg.astype(np.uint8) * 255, (w, h), interpolation=cv2.INTER_LINEAR) > 127
    return fg


# ----------------------------------------------------------------------------- choice
def estimate_foreground(rgb: np.ndarray, depth: np.ndarray | None = None, K=None, *,
                        threshold: float = 12.0, border: int = 4, target: np.ndarray | None = None) -> np.ndarray:
    """Boolean object mask of a view without alpha or mask file (priors in the module doc);
    `target`: the point the object's cameras look at, in this view's frame (prior 2)."""
    h, w = rgb.shape[:2]
    if depth is not None and depth.shape == (h, w):
        valid = depth > 0
        ring = _border(h, w, border)
        if valid.any() and valid[ring].mean() < 0.5:  # depth of the object alone: its mask
            return valid
        if valid.mean() > 0.8:
            fg = depth_foreground(depth, K, target=target)
            if fg is not None and fg.mean() > 0.002:
                return fg
    try:
        fg, residual = backdrop_foreground(rgb, threshold=threshold, border=border)
    except ItemError:
        residual = None
    if residual is not None and residual <= UNIFORM_RESIDUAL:
        return fg
    return grabcut_foreground(rgb)
