"""Exact ray casting of analytic solids (lengths in metres).

Every primitive is a convex solid in its own frame (``world = R @ local + center``). A
primitive reports *all* ray parameters where the ray meets its boundary (one row per
surface: box faces, cone side roots, caps), which lets a :class:`Difference` (outer minus
inner, e.g. a mug wall) keep only the boundary points that belong to the difference; the
first hit is the smallest kept parameter. Rays are ``o + t d`` with ``d`` scaled so that its
camera-z component is 1, so ``t`` is the metric depth along the camera axis.
"""
from __future__ import annotations

import math
import numpy as np

# Boundary tolerance (m): points on a shared boundary (a cup rim) must count as inside.
_TOL = 1e-9
# Hits closer than this (m) are ignored: the ray starts at the camera centre.
T_MIN = 1e-6


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-30)


def rotation(axis: str, angle: float) -> np.ndarray:
    """Rotation matrix (3x3) about a world axis 'x', 'y' or 'z' by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], float)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], float)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], float)


def frame_from_z(axis: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector ``axis`` (for tilted cylinders)."""
    z = _normalize(np.asarray(axis, float))
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = _normalize(np.cross(helper, z))
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class Primitive:
    """A convex solid placed by ``center`` (m) and rotation ``R`` (local -> world)."""

    def __init__(self, center, R=None):
        self.center = np.asarray(center, float)
        self.R = np.eye(3) if R is None else np.asarray(R, float)

    # Row vectors: local = (p - c) @ R == R^T (p - c).
    def to_local(self, p: np.ndarray) -> np.ndarray:
        return (p - self.center) @ self.R

    def dir_to_local(self, d: np.ndarray) -> np.ndarray:
        return d @ self.R

    def candidates(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Ray parameters (K, N) of boundary crossings, ``inf`` where there is none."""
        ol, dl = self.to_local(o), self.dir_to_local(d)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = self._candidates_local(ol, dl)
        return np.where(np.isfinite(t), t, np.inf)

    def inside(self, p: np.ndarray, tol: float = _TOL) -> np.ndarray:
        """Boolean (...,) whether world points lie in the solid grown by ``tol`` (m)."""
        return self._inside_local(self.to_local(p), tol)

    def normal(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normals (N, 3) in world axes at boundary points ``p``."""
        return _normalize(self._normal_local(self.to_local(p)) @ self.R.T)

    def corners(self) -> np.ndarray:
        """World corners (8, 3) of a box that encloses the solid."""
        h = self._half_extent()
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return (signs * h) @ self.R.T + self.center

    def extents(self) -> np.ndarray:
        """Full local extents (3,) in metres (the texture frame follows the longest one)."""
        return 2 * self._half_extent()

    @property
    def volume(self) -> float:
        raise NotImplementedError

    def _candidates_local(self, o, d):
        raise NotImplementedError

    def _inside_local(self, p, tol):
        raise NotImplementedError

    def _normal_local(self, p):
        raise NotImplementedError

    def _half_extent(self) -> np.ndarray:
        raise NotImplementedError


class Box(Primitive):
    """Rectangular block of half extents ``half`` (m, local x, y, z)."""

    def __init__(self, center, half, R=None):
        super().__init__(center, R)
        self.half = np.asarray(half, float)

    def _candidates_local(self, o, d):
        o = np.broadcast_to(o, d.shape)
        rows = []
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            for s in (-1.0, 1.0):
                t = (s * self.half[i] - o[:, i]) / d[:, i]
                pj = o[:, j] + t * d[:, j]
                pk = o[:, k] + t * d[:, k]
                ok = (np.abs(pj) <= self.half[j] + _TOL) & (np.abs(pk) <= self.half[k] + _TOL)
                rows.append(np.where(ok, t, np.inf))
        return np.stack(rows)

    def _inside_local(self, p, tol):
        return np.all(np.abs(p) <= self.half + tol, axis=-1)

    def _normal_local(self, p):
        # The face the point is closest to (relative to the half extent).
        gap = self.half - np.abs(p)
        axis = np.argmin(gap, axis=-1)
        n = np.zeros_like(p)
        n[np.arange(len(p)), axis] = np.sign(p[np.arange(len(p)), axis])
        return n

    def _half_extent(self):
        return self.half

    @property
    def volume(self) -> float:
        return float(8 * np.prod(self.half))


class Frustum(Primitive):
    """Capped cone frustum (a cylinder when both radii agree) along local z.

    ``r_bottom`` at local z = -height/2, ``r_top`` at +height/2 (m).
    """

    def __init__(self, center, r_bottom: float, r_top: float, height: float, R=None):
        super().__init__(center, R)
        self.r0, self.r1, self.h = float(r_bottom), float(r_top), float(height) / 2
        self.rm = (self.r0 + self.r1) / 2
        self.k = (self.r1 - self.r0) / float(height)

    def radius_at(self, z):
        return self.rm + self.k * z

    def _candidates_local(self, o, d):
        o = np.broadcast_to(o, d.shape)
        ox, oy, oz = o[:, 0], o[:, 1], o[:, 2]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        k, rm = self.k, self.rm
        ro = rm + k * oz
        a = dx * dx + dy * dy - k * k * dz * dz
        b = 2 * (ox * dx + oy * dy - k * ro * dz)
        c = ox * ox + oy * oy - ro * ro
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0))
        # Nearly-degenerate a (ray parallel to the cone side): one root -c/b.
        small = np.abs(a) < 1e-14
        a_safe = np.where(small, 1.0, a)
        t1 = np.where(small, -c / b, (-b - sq) / (2 * a_safe))
        t2 = np.where(small, np.inf, (-b + sq) / (2 * a_safe))
        rows = []
        for t in (t1, t2):
            z = oz + t * dz
            ok = (disc >= 0) & (np.abs(z) <= self.h + _TOL) & (rm + k * z >= 0)
            rows.append(np.where(ok, t, np.inf))
        for s, r in ((-1.0, self.r0), (1.0, self.r1)):
            t = (s * self.h - oz) / dz
            x, y = ox + t * dx, oy + t * dy
            rows.append(np.where(x * x + y * y <= r * r + _TOL, t, np.inf))
        return np.stack(rows)

    def _inside_local(self, p, tol):
        z = p[..., 2]
        r = self.radius_at(np.clip(z, -self.h, self.h)) + tol
        return (np.abs(z) <= self.h + tol) & (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r)

    def _normal_local(self, p):
        z = p[:, 2]
        rho = np.hypot(p[:, 0], p[:, 1])
        side = np.stack([p[:, 0] / np.maximum(rho, 1e-30), p[:, 1] / np.maximum(rho, 1e-30),
                         np.full_like(z, -self.k)], axis=1)
        cap = np.zeros_like(p)
        cap[:, 2] = np.sign(z)
        # Cap when the point is closer to a cap plane than to the side surface.
        on_cap = (self.h - np.abs(z)) < np.abs(self.radius_at(z) - rho)
        return np.where(on_cap[:, None], cap, side)

    def _half_extent(self):
        r = max(self.r0, self.r1)
        return np.array([r, r, self.h])

    @property
    def volume(self) -> float:
        return frustum_volume(self.r0, self.r1, 2 * self.h)


class Ellipsoid(Primitive):
    """Ellipsoid with semi-axes ``semi`` (m, local x, y, z)."""

    def __init__(self, center, semi, R=None):
        super().__init__(center, R)
        self.semi = np.asarray(semi, float)

    def _candidates_local(self, o, d):
        o = np.broadcast_to(o, d.shape) / self.semi
        d = d / self.semi
        a = np.sum(d * d, axis=1)
        b = 2 * np.sum(o * d, axis=1)
        c = np.sum(o * o, axis=1) - 1
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0))
        ok = disc >= 0
        return np.stack([np.where(ok, (-b - sq) / (2 * a), np.inf),
                         np.where(ok, (-b + sq) / (2 * a), np.inf)])

    def _inside_local(self, p, tol):
        q = p / (self.semi + tol)
        return np.sum(q * q, axis=-1) <= 1

    def _normal_local(self, p):
        return p / self.semi ** 2

    def _half_extent(self):
        return self.semi

    @property
    def volume(self) -> float:
        return float(4 / 3 * math.pi * np.prod(self.semi))


def frustum_volume(r0: float, r1: float, height: float) -> float:
    """Volume (m^3) of a cone frustum with end radii r0, r1 and the given height (m)."""
    return math.pi * height / 3 * (r0 * r0 + r0 * r1 + r1 * r1)


# ----------------------------------------------------------------------------- shapes
class Shape:
    """A renderable solid: the first hit of a ray, its normal, its exact volume."""

    prims: list[Primitive]

    def first_hit(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(t (N,), index of the primitive hit (N,) int8); t = inf on a miss."""
        raise NotImplementedError

    def inside(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def corners(self) -> np.ndarray:
        return self.prims[0].corners()

    @property
    def volume(self) -> float:
        raise NotImplementedError


def _first(t: np.ndarray) -> np.ndarray:
    t = np.where(t > T_MIN, t, np.inf)
    return t.min(axis=0)


class Solid(Shape):
    """One primitive used as is."""

    def __init__(self, prim: Primitive):
        self.prims = [prim]

    def first_hit(self, o, d):
        t = _first(self.prims[0].candidates(o, d))
        return t, np.zeros(t.shape, np.int8)

    def inside(self, p):
        return self.prims[0].inside(p, 0.0)

    @property
    def volume(self) -> float:
        return self.prims[0].volume


class Difference(Shape):
    """``outer`` minus ``inner``: hollow vessels, tubes, shades and boxes.

    The boundary of A \\ B is (boundary of A outside B) + (boundary of B inside A), which
    is exactly what :meth:`first_hit` keeps. ``volume`` (m^3) is passed in by the builder,
    which knows the exact overlap of the two solids.
    """

    def __init__(self, outer: Primitive, inner: Primitive, volume: float):
        self.prims = [outer, inner]
        self._volume = float(volume)

    def first_hit(self, o, d):
        outer, inner = self.prims
        ta = outer.candidates(o, d)
        tb = inner.candidates(o, d)
        pa = o + ta[..., None] * d  # (K, N, 3); inf rows are masked below anyway
        pb = o + tb[..., None] * d
        with np.errstate(invalid="ignore"):
            keep_a = ~inner.inside(pa, -_TOL)  # not strictly inside the cavity
            keep_b = outer.inside(pb, _TOL)
        ta = _first(np.where(keep_a & np.isfinite(ta), ta, np.inf))
        tb = _first(np.where(keep_b & np.isfinite(tb), tb, np.inf))
        which = (tb < ta).astype(np.int8)
        return np.minimum(ta, tb), which

    def inside(self, p):
        return self.prims[0].inside(p, 0.0) & ~self.prims[1].inside(p, 0.0)

    @property
    def volume(self) -> float:
        return self._volume


# ----------------------------------------------------------------------------- builders
def hollow_frustum(center, r_bottom: float, r_top: float, height: float, wall: float,
                   bottom: float | None, top: float | None, R=None) -> Difference:
    """A vessel wall: outer frustum minus a cavity ``wall`` (m) narrower at every height.

    ``bottom``/``top`` are the floor and roof thicknesses (m); ``None`` leaves that end
    open (a mug top, both ends of a lamp shade). The volume is exact: the cavity has the
    outer slope, so inside the outer z range it is itself a frustum.
    """
    if wall >= min(r_bottom, r_top):
        raise ValueError("wall thicker than the radius")
    H = float(height)
    k = (r_top - r_bottom) / H
    ext = 0.05 * H + 2 * wall  # an open end's cavity pokes out so no cap remains
    z_lo = -H / 2 + bottom if bottom is not None else -H / 2 - ext
    z_hi = H / 2 - top if top is not None else H / 2 + ext
    r_in = lambda z: (r_bottom + r_top) / 2 + k * z - wall  # noqa: E731
    R = np.eye(3) if R is None else np.asarray(R, float)
    center = np.asarray(center, float)
    zc = (z_lo + z_hi) / 2
    outer = Frustum(center, r_bottom, r_top, H, R)
    inner = Frustum(center + R[:, 2] * zc, r_in(z_lo), r_in(z_hi), z_hi - z_lo, R)
    c_lo, c_hi = max(z_lo, -H / 2), min(z_hi, H / 2)
    vol = outer.volume - frustum_volume(r_in(c_lo), r_in(c_hi), c_hi - c_lo)
    return Difference(outer, inner, vol)


def hollow_box(center, size, wall: float, bottom: float | None = None,
               top: float | None = None, R=None) -> Difference:
    """A box of full ``size`` (m) with side walls ``wall`` and floor/roof thicknesses
    ``bottom``/``top`` (``None`` = open end). Volume exact (outer minus clipped cavity)."""
    size = np.asarray(size, float)
    H = size[2]
    ext = 0.05 * H + 2 * wall
    z_lo = -H / 2 + (bottom if bottom is not None else -ext)
    z_hi = H / 2 - (top if top is not None else -ext)
    R = np.eye(3) if R is None else np.asarray(R, float)
    center = np.asarray(center, float)
    inner_half = np.array([size[0] / 2 - wall, size[1] / 2 - wall, (z_hi - z_lo) / 2])
    outer = Box(center, size / 2, R)
    inner = Box(center + R[:, 2] * (z_lo + z_hi) / 2, inner_half, R)
    c_lo, c_hi = max(z_lo, -H / 2), min(z_hi, H / 2)
    vol = outer.volume - 4 * inner_half[0] * inner_half[1] * (c_hi - c_lo)
    return Difference(outer, inner, vol)

