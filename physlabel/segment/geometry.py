"""Geometric cues from metric depth and intrinsics for the classical segmenter.

Surface points are back-projected with K (pixel centres at integer coordinates); the
normal of a pixel is the cross product of its horizontal and vertical tangents, each
taken on the side (forward or backward difference) where the surface is straighter
(smaller second difference), so normals stay sharp up to a crease or depth jump, and
turned towards the camera.

Per 4-neighbour pixel pair (p, q), horizontal pairs first, then vertical:
- jump: depth discontinuity strength 0..1, from how much longer the 3-D step p -> q is
  than the steps next to it (and than a few pixel footprints);
- crease: 0..1 from the angle between the normals one pixel outside the pair (half at
  2/3 of `crease_deg`, full at it), not where the pair straddles a jump;
- convex / concave: the crease split by the classic convexity test: the boundary is
  concave when the normals point towards each other, (n_b - n_a) . (p_b - p_a) < 0.
`cut` marks pixels the superpixels must not cross (a jump, or a crease of at least
`crease_deg` between the pair's own normals).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_FOV_DEG = 45.0  # assumed field of view when a view has depth but no K


@dataclass
class PairCues:
    jump: tuple[np.ndarray, np.ndarray]  # (h, w-1) horizontal pairs, (h-1, w) vertical pairs
    concave: tuple[np.ndarray, np.ndarray]
    convex: tuple[np.ndarray, np.ndarray]
    cut: np.ndarray  # (h, w) bool

    def flat(self, name: str) -> np.ndarray:
        hor, ver = getattr(self, name)
        return np.concatenate([hor.ravel(), ver.ravel()]).astype(np.float64)


def intrinsics(K, shape) -> tuple[float, float, float, float]:
    h, w = shape
    if K is None:
        f = 0.5 * max(h, w) / np.tan(np.radians(DEFAULT_FOV_DEG) / 2)
        return f, f, (w - 1) / 2, (h - 1) / 2
    K = np.asarray(K, np.float64)
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def backproject(depth: np.ndarray, K=None) -> np.ndarray:
    """(h, w, 3) camera-frame points (OpenCV axes) of a z-depth map."""
    h, w = depth.shape
    fx, fy, cx, cy = intrinsics(K, depth.shape)
    x = ((np.arange(w, dtype=np.float32) - cx) / fx)[None, :] * depth
    y = ((np.arange(h, dtype=np.float32) - cy) / fy)[:, None] * depth
    return np.stack([x, y, depth], -1).astype(np.float32)


def _shift(a: np.ndarray, k: int, axis: int, fill) -> np.ndarray:
    """a shifted so out[i] = a[i + k] along axis (fill outside)."""
    out = np.full_like(a, fill)
    n = a.shape[axis]
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    if k >= 0:
        src[axis], dst[axis] = slice(k, n), slice(0, n - k)
    else:
        src[axis], dst[axis] = slice(0, n + k), slice(-k, n)
    out[tuple(dst)] = a[tuple(src)]
    return out


def _tangent(P: np.ndarray, valid: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: the one-sided difference along axis on the straighter side, and its validity."""
    inf = np.float32(np.inf)
    Pn = np.where(valid[..., None], P, np.nan)
    p1, p2 = _shift(Pn, 1, axis, np.nan), _shift(Pn, 2, axis, np.nan)
    m1, m2 = _shift(Pn, -1, axis, np.nan), _shift(Pn, -2, axis, np.nan)
    fwd, bwd = p1 - Pn, Pn - m1
    rf = np.linalg.norm(p2 - 2 * p1 + Pn, axis=-1)
    rb = np.linalg.norm(Pn - 2 * m1 + m2, axis=-1)
    # without a second neighbour, fall back to the step length (shorter = more likely the same surface)
    lf, lb = np.linalg.norm(fwd, axis=-1), np.linalg.norm(bwd, axis=-1)
    rf = np.where(np.isnan(rf), lf * 4, rf)
    rb = np.where(np.isnan(rb), lb * 4, rb)
    rf = np.where(np.isnan(rf), inf, rf)
    rb = np.where(np.isnan(rb), inf, rb)
    t = np.where((rf <= rb)[..., None], fwd, bwd)
    ok = np.isfinite(np.minimum(rf, rb)) & valid
    return np.nan_to_num(t), ok


def normals(P: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals facing the camera and their validity."""
    tx, okx = _tangent(P, valid, 1)
    ty, oky = _tangent(P, valid, 0)
    n = np.cross(tx, ty)
    n *= -np.sign((n * P).sum(-1, keepdims=True) + 1e-20)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = okx & oky & (norm[..., 0] > 0)
    return (n / np.maximum(norm, 1e-20)).astype(np.float32), ok


def _ramp(x, lo, hi):
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0)


def _axis_cues(P, n, ok, valid, footprint, axis, crease_rad):
    """Cues of the pairs (i, i+1) along axis, shape of P minus one along axis."""
    step = np.linalg.norm(np.diff(P, axis=axis), axis=-1)  # pair (i, i+1)
    vpair = np.logical_and(_cut(valid, 0, axis), _cut(valid, 1, axis))
    step = np.where(vpair, step, np.nan)
    before = _shift(step, -1, axis, np.nan)
    after = _shift(step, 1, axis, np.nan)
    ref = np.fmax(before, after)  # nan only when both are missing
    fp = np.minimum(_cut(footprint, 0, axis), _cut(footprint, 1, axis))
    ratio = step / np.fmax(np.nan_to_num(ref, nan=0.0), fp)
    jump = np.where(vpair, _ramp(ratio, 2.5, 4.0) * (step > 2.5 * fp), 0.0)
    # normals one pixel outside the pair: a = i - 1, b = i + 2
    L = P.shape[axis]
    ia = np.clip(np.arange(L - 1) - 1, 0, L - 1)
    ib = np.clip(np.arange(L - 1) + 2, 0, L - 1)
    na, nb = np.take(n, ia, axis), np.take(n, ib, axis)
    pa, pb = np.take(P, ia, axis), np.take(P, ib, axis)
    okab = np.take(ok, ia, axis) & np.take(ok, ib, axis)
    cosang = np.clip((na * nb).sum(-1), -1.0, 1.0)
    angle = np.arccos(cosang)
    crease = _ramp(angle, crease_rad / 3, crease_rad) * okab
    # no crease across a jump next to or at the pair
    near_jump = np.maximum(jump, np.maximum(_shift(jump, -1, axis, 0.0), _shift(jump, 1, axis, 0.0)))
    crease = crease * (1.0 - near_jump)
    conv = ((nb - na) * (pb - pa)).sum(-1)
    concave = crease * (conv < 0)
    convex = crease * (conv >= 0)
    # sharp crease between the pair's own normals, for the cut mask
    own = np.clip((_cut(n, 0, axis) * _cut(n, 1, axis)).sum(-1), -1.0, 1.0) < np.cos(crease_rad)
    own &= _cut(ok, 0, axis) & _cut(ok, 1, axis)
    return jump.astype(np.float32), concave.astype(np.float32), convex.astype(np.float32), own | (jump > 0.5)


def _cut(a, first: int, axis: int):
    """a without its last (first=0) or first (first=1) entry along axis."""
    n = a.shape[axis]
    sl = [slice(None)] * a.ndim
    sl[axis] = slice(0, n - 1) if first == 0 else slice(1, n)
    return a[tuple(sl)]


def pair_cues(depth: np.ndarray, fg: np.ndarray, K=None, crease_deg: float = 30.0) -> PairCues:
    valid = (depth > 0) & fg
    P = backproject(depth, K)
    n, ok = normals(P, valid)
    fx, fy, _, _ = intrinsics(K, depth.shape)
    footprint = depth / np.float32(min(fx, fy))
    rad = np.radians(crease_deg)
    jh, cch, cvh, cut_h = _axis_cues(P, n, ok, valid, footprint, 1, rad)
    jv, ccv, cvv, cut_v = _axis_cues(P, n, ok, valid, footprint, 0, rad)
    cut = np.zeros(depth.shape, bool)
    cut[:, :-1] |= cut_h  # mark the left / top pixel of a cut pair: a 1-pixel barrier
    cut[:-1, :] |= cut_v
    return PairCues(jump=(jh, jv), concave=(cch, ccv), convex=(cvh, cvv), cut=cut & valid)


def look_at_point(c2ws, max_angle_deg: float = 10.0) -> np.ndarray | None:
    """The world point the cameras look at (least squares over their optical axes), or None
    when fewer than two views have a pose, the axes are nearly parallel, the point lies
    behind a camera, or a camera's axis passes more than `max_angle_deg` from it (the
    cameras do not orbit one object). c2w: OpenCV axes, so the axis is the third column."""
    poses = [np.asarray(c, np.float64).reshape(4, 4) for c in c2ws if c is not None]
    if len(poses) < 2:
        return None
    origins = np.array([p[:3, 3] for p in poses])
    axes = np.array([p[:3, 2] / np.linalg.norm(p[:3, 2]) for p in poses])
    projectors = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # onto the plane across each axis
    A, b = projectors.sum(0), np.einsum("nij,nj->i", projectors, origins)
    eig = np.linalg.eigvalsh(A)
    if eig[0] < 0.05 * len(poses):  # all axes (nearly) parallel: no single crossing
        return None
    point = np.linalg.solve(A, b)
    to_point = point - origins
    dist = np.linalg.norm(to_point, axis=1)
    cos = np.einsum("ni,ni->n", to_point, axes) / np.maximum(dist, 1e-12)
    if (cos < np.cos(np.radians(max_angle_deg))).any():
        return None
    return point


def world_to_camera(point: np.ndarray, c2w) -> np.ndarray:
    """A world point in a view's camera frame (OpenCV axes)."""
    P = np.asarray(c2w, np.float64).reshape(4, 4)
    return P[:3, :3].T @ (np.asarray(point, np.float64) - P[:3, 3])
