"""Render one view of an object: exact depth, part ids and a shaded RGB image."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physlabel.synth.appearance import Look, albedo, shade
from physlabel.synth.cameras import Camera, pixel_rays, project
from physlabel.synth.templates import ObjectSpec


@dataclass
class View:
    rgb: np.ndarray  # uint8 (H, W, 3); background colour where there is no object
    mask: np.ndarray  # bool (H, W)
    depth: np.ndarray  # float32 (H, W), metres along the camera z axis, 0 = background
    parts: np.ndarray  # uint8 (H, W), 1-based part ids, 0 = background


def texture_frame(spec: ObjectSpec) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per part (origin (3,), world->texture matrix (3, 3)): the frame of its first
    primitive with the axes reordered longest first, so wood grain runs along a leg."""
    frames = []
    for part in spec.parts:
        prim = part.shapes[0].prims[0]
        order = np.argsort(-prim.extents(), kind="stable")
        frames.append((prim.center, prim.R[:, order]))
    return frames


def _rect(cam: Camera, corners: np.ndarray) -> np.ndarray | None:
    """Flat pixel indices of the screen rectangle that encloses ``corners`` (None = off screen)."""
    W, H = cam.width, cam.height
    u, v, z = project(cam, corners)
    if np.any(z <= 1e-6):
        return np.arange(W * H)  # straddles the camera plane: test every pixel
    u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, W - 1)
    v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, H - 1)
    if u0 > u1 or v0 > v1:
        return None
    return (np.arange(v0, v1 + 1)[:, None] * W + np.arange(u0, u1 + 1)[None, :]).ravel()


def cast(shapes, cam: Camera, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit per pixel of ``shapes`` [(part id, Shape)]: flat (depth (inf = miss),
    part id (0 = miss), index into shapes, primitive hit)."""
    W, H = cam.width, cam.height
    o = cam.center[None, :]
    depth = np.full(W * H, np.inf)
    part = np.zeros(W * H, np.int32)
    shape_of = np.full(W * H, -1, np.int32)
    which = np.zeros(W * H, np.int8)
    for si, (pid, s) in enumerate(shapes):
        idx = _rect(cam, s.corners())
        if idx is None:
            continue
        t, w = s.first_hit(o, dirs[idx])
        closer = t < depth[idx]
        sel = idx[closer]
        depth[sel], part[sel], shape_of[sel], which[sel] = t[closer], pid, si, w[closer]
    return depth, part, shape_of, which


def hit_normals(shapes, p: np.ndarray, shape_of: np.ndarray, which: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normals facing the camera, unit vectors towards the camera) at hit points ``p``."""
    n = np.zeros_like(p)
    key = shape_of.astype(np.int64) * 2 + which
    for k in np.unique(key):
        rows = np.flatnonzero(key == k)
        prim = shapes[k // 2][1].prims[k % 2]
        n[rows] = prim.normal(p[rows])
    view = -d / np.linalg.norm(d, axis=1, keepdims=True)
    # Two-sided: inside faces of shades and cups face the camera too.
    n *= np.where(np.sum(n * view, axis=1) < 0, -1.0, 1.0)[:, None]
    return n, view


def surface(shapes, cam: Camera, dirs: np.ndarray, depth, part, shape_of, which):
    """Per hit pixel of a cast: (flat pixel indices, world points, normals, view vectors,
    [(part id, rows of that part)])."""
    hit = np.flatnonzero(part > 0)
    d = dirs[hit]
    p = cam.center[None, :] + depth[hit, None] * d
    n, view = hit_normals(shapes, p, shape_of[hit], which[hit], d)
    ids = part[hit]
    return hit, p, n, view, [(int(pid), np.flatnonzero(ids == pid)) for pid in np.unique(ids)]


def object_shapes(spec: ObjectSpec) -> list:
    return [(pid, s) for pid, p in enumerate(spec.parts, 1) for s in p.shapes]


def render_view(spec: ObjectSpec, looks: list[Look], frames, cam: Camera, light: np.ndarray,
                backdrop: np.ndarray) -> View:
    """Ray-cast every part, keep the nearest hit per pixel, and shade it.

    ``light`` is the unit direction towards the key light (world), ``backdrop`` the
    (H, W, 3) background in [0, 1].
    """
    W, H = cam.width, cam.height
    dirs = pixel_rays(cam)
    shapes = object_shapes(spec)
    depth, part, shape_of, which = cast(shapes, cam, dirs)
    rgb = backdrop.reshape(-1, 3).copy()
    if (part > 0).any():
        fg, p, n, view, by_part = surface(shapes, cam, dirs, depth, part, shape_of, which)
        for pid, rows in by_part:
            origin, M = frames[pid - 1]
            look = looks[pid - 1]
            alb = albedo(look, (p[rows] - origin) @ M)
            rgb[fg[rows]] = shade(look, alb, n[rows], view[rows], light, rgb[fg[rows]])
    img = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(H, W, 3)
    mask = (part > 0).reshape(H, W)
    dep = np.where(np.isfinite(depth), depth, 0).astype(np.float32).reshape(H, W)
    return View(img, mask, dep, part.astype(np.uint8).reshape(H, W))
