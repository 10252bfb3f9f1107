"""Object templates: household assemblies of 2-7 parts built from analytic primitives.

World frame: z up, the object stands on z = 0, lengths in metres. Each template draws its
proportions and materials from a numpy Generator, so an object is a pure function of its
random stream. Parts never overlap (they touch at most), so a part's ``volume_m3`` is its
own material volume and the object mass is the plain sum of density x volume.

A part is ``solid`` (all of its primitives are full material) or ``shell`` (a wall of
``thickness_m``: mug walls, lamp shades, boxes, metal tubes); a shell's volume is the exact
volume of the wall (outer solid minus cavity), see docs/synth.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from physlabel.synth.geometry import (Box, Ellipsoid, Frustum, Shape, Solid, frame_from_z,
                                      hollow_box, hollow_frustum)


@dataclass
class Part:
    name: str
    material: str
    shapes: list[Shape]
    kind: str = "solid"  # "solid" or "shell"
    thickness_m: float | None = None  # wall thickness of a shell part

    @property
    def volume_m3(self) -> float:
        return float(sum(s.volume for s in self.shapes))


@dataclass
class ObjectSpec:
    template: str
    parts: list[Part]
    dims: dict[str, float] = field(default_factory=dict)  # headline sizes (m), informative

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds (lo, hi) in metres, conservative for tilted parts."""
        pts = np.concatenate([s.corners() for p in self.parts for s in p.shapes])
        return pts.min(axis=0), pts.max(axis=0)


# ----------------------------------------------------------------------------- helpers
def _u(rng: np.random.Generator, a: float, b: float) -> float:
    return float(rng.uniform(a, b))


def pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    """One key drawn with probability proportional to its weight (dict order is fixed)."""
    keys = list(weights)
    p = np.array([weights[k] for k in keys], float)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


def block(x: float, y: float, z0: float, sx: float, sy: float, sz: float, R=None) -> Solid:
    """Box of full size (sx, sy, sz) whose bottom face centre is at (x, y, z0)."""
    return Solid(Box((x, y, z0 + sz / 2), (sx / 2, sy / 2, sz / 2), R))


def cylinder(x: float, y: float, z0: float, r: float, h: float, r_top: float | None = None) -> Solid:
    """Upright cylinder (or frustum when r_top is given) standing on z0."""
    return Solid(Frustum((x, y, z0 + h / 2), r, r if r_top is None else r_top, h))


def tube(x: float, y: float, z0: float, r: float, h: float, wall: float) -> Shape:
    """Upright closed metal tube (end caps of the wall thickness)."""
    return hollow_frustum((x, y, z0 + h / 2), r, r, h, wall, wall, wall)


def upholstered(material: str, rng, center, size) -> tuple[Shape, str, float | None]:
    """A cushion-like block. Fabric and leather parts are a closed shell whose wall lumps
    cover and padding (fabric 10-20 mm, leather 4-7 mm): the cover material's density times
    the full block volume would make a sofa weigh half a tonne."""
    if material == "fabric":
        wall = _u(rng, 0.01, 0.02)
    elif material == "leather":
        wall = _u(rng, 0.004, 0.007)
    else:
        return Solid(Box(center, np.asarray(size, float) / 2)), "solid", None
    wall = min(wall, 0.3 * min(size))
    return hollow_box(center, size, wall, wall, wall), "shell", wall


def _cushion(name: str, material: str, rng, x: float, y: float, z0: float, sx: float, sy: float, sz: float) -> Part:
    shape, kind, wall = upholstered(material, rng, (x, y, z0 + sz / 2), (sx, sy, sz))
    return Part(name, material, [shape], kind, wall)


def _leg_shape(kind: str, x: float, y: float, z0: float, size: float, h: float, wall: float) -> Shape:
    if kind == "square":
        return block(x, y, z0, size, size, h)
    if kind == "tube":
        return tube(x, y, z0, size / 2, h, wall)
    return cylinder(x, y, z0, size / 2, h)


def _legs(rng, material: str, xs, ys, z0: float, h: float, name: str = "legs",
          size: float | None = None) -> tuple[Part, float]:
    """Four (or len(xs)) legs in one part; wood is square, metal hollow tube, plastic round."""
    if material == "wood":
        kind, size = "square", size or _u(rng, 0.03, 0.045)
    elif material in ("steel", "aluminum"):
        kind, size = "tube", size or _u(rng, 0.02, 0.03)
    else:
        kind, size = "round", size or _u(rng, 0.03, 0.04)
    wall = _u(rng, 0.0012, 0.002)
    shapes = [_leg_shape(kind, x, y, z0, size, h, wall) for x, y in zip(xs, ys)]
    if kind == "tube":
        return Part(name, material, shapes, "shell", wall), size
    return Part(name, material, shapes), size


def _corners(w: float, d: float, inset: float):
    xs = [-w / 2 + inset, w / 2 - inset, w / 2 - inset, -w / 2 + inset]
    ys = [-d / 2 + inset, -d / 2 + inset, d / 2 - inset, d / 2 - inset]
    return xs, ys


def _feet(rng, xs, ys, r: float, name: str = "feet") -> tuple[Part, float]:
    h = _u(rng, 0.006, 0.012)
    mat = pick(rng, {"rubber": 3, "plastic": 1.5, "foam": 0.3})
    return Part(name, mat, [cylinder(x, y, 0.0, r, h) for x, y in zip(xs, ys)]), h


# ----------------------------------------------------------------------------- templates
def chair(rng) -> ObjectSpec:
    w, d, seat_h = _u(rng, 0.40, 0.52), _u(rng, 0.40, 0.50), _u(rng, 0.42, 0.48)
    leg_mat = pick(rng, {"wood": 5, "steel": 3, "aluminum": 1.5, "plastic": 1})
    seat_mat = pick(rng, {"wood": {"wood": 6, "fabric": 2.5, "leather": 1.5, "plastic": 0.5},
                          "plastic": {"plastic": 8, "fabric": 1}}.get(
        leg_mat, {"fabric": 3, "leather": 2, "plastic": 2.5, "wood": 2.5}))
    seat_t = {"wood": (0.02, 0.03), "plastic": (0.012, 0.02)}.get(seat_mat, (0.05, 0.08))
    seat_t = _u(rng, *seat_t)
    parts = []
    foot_h = 0.0
    ls = 0.035 if leg_mat == "wood" else 0.025
    xs, ys = _corners(w, d, ls / 2 + _u(rng, 0.0, 0.02))
    if leg_mat in ("steel", "aluminum") and rng.random() < 0.7:
        feet, foot_h = _feet(rng, xs, ys, ls / 2 + 0.001)
        parts.append(feet)
    seat_z = seat_h - seat_t
    legs, ls = _legs(rng, leg_mat, xs, ys, foot_h, seat_z - foot_h, size=ls)
    parts.insert(0, legs)
    parts.insert(0, _cushion("seat", seat_mat, rng, 0, 0, seat_z, w, d, seat_t))
    if seat_mat == "wood" and rng.random() < 0.3:
        cush_mat = pick(rng, {"fabric": 3, "leather": 1, "foam": 0.5})
        # Between the back posts and 1 cm in from the front edge, so nothing overlaps.
        front, back = -d / 2 + 0.01, ys[2] - ls / 2 - 0.002
        cw = (xs[1] - xs[0]) - ls - 0.004
        parts.append(_cushion("cushion", cush_mat, rng, 0, (front + back) / 2, seat_h, cw, back - front,
                              _u(rng, 0.025, 0.05)))
    back_h = _u(rng, 0.3, 0.45)
    post_y = ys[2]
    posts = [_leg_shape("square" if leg_mat == "wood" else "tube" if legs.kind == "shell" else "round",
                        x, post_y, seat_h, ls, back_h, legs.thickness_m or 0.0) for x in (xs[2], xs[3])]
    parts.append(Part("back posts", leg_mat, posts, legs.kind, legs.thickness_m))
    back_mat = seat_mat if rng.random() < 0.7 else pick(rng, {"wood": 2, "plastic": 1, "fabric": 1})
    panel_h = back_h * _u(rng, 0.35, 0.7)
    panel_t = _u(rng, 0.015, 0.025) if back_mat in ("wood", "plastic") else _u(rng, 0.03, 0.05)
    inner_w = (xs[2] - xs[3]) - ls
    parts.append(_cushion("backrest", back_mat, rng, 0, post_y, seat_h + back_h - panel_h,
                          inner_w, min(panel_t, ls), panel_h))
    return ObjectSpec("chair", parts, {"width": w, "depth": d, "seat_height": seat_h})


def table(rng) -> ObjectSpec:
    height = _u(rng, 0.7, 0.78)
    top_mat = pick(rng, {"wood": 6, "glass": 2, "stone": 1.5, "plastic": 0.5})
    top_t = {"wood": (0.025, 0.04), "glass": (0.008, 0.012), "stone": (0.02, 0.03)}.get(top_mat, (0.02, 0.025))
    top_t = _u(rng, *top_t)
    parts: list[Part] = []
    if rng.random() < 0.3:  # round pedestal table
        r = _u(rng, 0.35, 0.6)
        base_mat = pick(rng, {"steel": 3, "stone": 2, "wood": 1})
        col_mat = base_mat if base_mat != "stone" else pick(rng, {"steel": 2, "wood": 1})
        base_h, base_r = _u(rng, 0.008, 0.015) if base_mat == "steel" else _u(rng, 0.02, 0.04), _u(rng, 0.2, 0.3)
        col_r = _u(rng, 0.03, 0.06)
        parts.append(Part("top", top_mat, [cylinder(0, 0, height - top_t, r, top_t)]))
        if col_mat == "steel":
            wall = _u(rng, 0.0015, 0.003)
            parts.append(Part("column", col_mat, [tube(0, 0, base_h, col_r, height - top_t - base_h, wall)],
                              "shell", wall))
        else:
            parts.append(Part("column", col_mat, [cylinder(0, 0, base_h, col_r, height - top_t - base_h)]))
        parts.append(Part("base", base_mat, [cylinder(0, 0, 0, base_r, base_h)]))
        return ObjectSpec("table", parts, {"diameter": 2 * r, "height": height})
    length, width = _u(rng, 0.8, 1.8), _u(rng, 0.6, 1.0)
    leg_mat = pick(rng, {"wood": {"wood": 6, "steel": 2, "aluminum": 0.5},
                         "glass": {"steel": 4, "wood": 2, "aluminum": 2},
                         "stone": {"steel": 3, "wood": 3}}.get(top_mat, {"steel": 2, "plastic": 1}))
    ls = _u(rng, 0.045, 0.07) if leg_mat == "wood" else _u(rng, 0.03, 0.05)
    xs, ys = _corners(length, width, ls / 2 + _u(rng, 0.03, 0.1))
    parts.append(Part("top", top_mat, [block(0, 0, height - top_t, length, width, top_t)]))
    foot_h = 0.0
    feet = None
    if leg_mat != "wood" and rng.random() < 0.5:
        feet, foot_h = _feet(rng, xs, ys, ls / 2 + 0.002)
    legs, _ = _legs(rng, leg_mat, xs, ys, foot_h, height - top_t - foot_h, size=ls)
    parts.append(legs)
    if leg_mat == "wood" and rng.random() < 0.6:
        ah, at = _u(rng, 0.06, 0.1), _u(rng, 0.018, 0.025)
        z = height - top_t - ah
        span_x, span_y = (xs[1] - xs[0]) - ls, (ys[2] - ys[1]) - ls
        apron = [block(0, ys[0] + ls / 2 - at / 2, z, span_x, at, ah), block(0, ys[2] - ls / 2 + at / 2, z, span_x, at, ah),
                 block(xs[0] + ls / 2 - at / 2, 0, z, at, span_y, ah), block(xs[1] - ls / 2 + at / 2, 0, z, at, span_y, ah)]
        parts.append(Part("apron", "wood", apron))
    if feet is not None:
        parts.append(feet)
    return ObjectSpec("table", parts, {"length": length, "width": width, "height": height})


def stool(rng) -> ObjectSpec:
    seat_h = _u(rng, 0.45, 0.78)
    r = _u(rng, 0.15, 0.2)
    seat_mat = pick(rng, {"wood": 5, "leather": 1.5, "plastic": 1.5, "fabric": 1})
    seat_t = _u(rng, 0.025, 0.04) if seat_mat in ("wood", "plastic") else _u(rng, 0.05, 0.08)
    leg_mat = pick(rng, {"wood": 5, "steel": 3, "aluminum": 1})
    n = 3 if rng.random() < 0.4 else 4
    splay = math.radians(_u(rng, 4, 10))
    lr = _u(rng, 0.014, 0.02)
    top_r = r * _u(rng, 0.6, 0.75)
    wall = _u(rng, 0.0012, 0.002)
    seat_z = seat_h - seat_t
    az0 = _u(rng, 0, 2 * math.pi)
    leg_len = seat_z / math.cos(splay) - lr * math.tan(splay)
    foot = rng.random() < 0.5
    foot_h = _u(rng, 0.008, 0.012)
    legs, feet, tops, axes = [], [], [], []
    for i in range(n):
        az = az0 + 2 * math.pi * i / n
        radial = np.array([math.cos(az), math.sin(az), 0.0])
        axis = np.array([0, 0, -1.0]) * math.cos(splay) + radial * math.sin(splay)  # downward, outward
        # Highest point of the tilted top cap touches the seat's underside.
        top = radial * top_r + np.array([0, 0, seat_z - lr * math.sin(splay)])
        length = leg_len - (foot_h if foot else 0.0)
        R = frame_from_z(axis)
        c = top + axis * length / 2
        if leg_mat == "wood":
            legs.append(Solid(Frustum(c, lr, lr, length, R)))
        else:
            legs.append(hollow_frustum(c, lr, lr, length, wall, wall, wall, R))
        if foot:
            feet.append(Solid(Frustum(top + axis * (length + foot_h / 2), lr + 0.001, lr + 0.001, foot_h, R)))
        tops.append(top)
        axes.append(axis)
    if seat_mat in ("fabric", "leather"):  # padded seat: a shell, as in upholstered()
        sw = _u(rng, 0.01, 0.02) if seat_mat == "fabric" else _u(rng, 0.004, 0.007)
        seat = Part("seat", seat_mat, [hollow_frustum((0, 0, seat_z + seat_t / 2), r, r, seat_t, sw, sw, sw)], "shell", sw)
    else:
        seat = Part("seat", seat_mat, [cylinder(0, 0, seat_z, r, seat_t)])
    parts = [seat,
             Part("legs", leg_mat, legs, "solid" if leg_mat == "wood" else "shell",
                  None if leg_mat == "wood" else wall)]
    if seat_h > 0.6 and rng.random() < 0.7:
        s = 0.45 * seat_z / math.cos(splay)  # footrest bars at 45 % of the leg length
        pts = [tp + ax * s for tp, ax in zip(tops, axes)]
        bars = []
        br = lr * 0.7
        for i in range(n):
            a, b = pts[i], pts[(i + 1) % n]
            chord = np.linalg.norm(b - a)
            bars.append(Solid(Frustum((a + b) / 2, br, br, chord - 2 * lr - 0.004, frame_from_z(b - a))))
        parts.append(Part("footrest", leg_mat, bars))
    if foot:
        parts.append(Part("feet", pick(rng, {"rubber": 3, "plastic": 1}), feet))
    return ObjectSpec("stool", parts, {"seat_height": seat_h, "seat_diameter": 2 * r})


def shelf(rng) -> ObjectSpec:
    w, d, h = _u(rng, 0.6, 1.2), _u(rng, 0.25, 0.4), _u(rng, 0.8, 1.9)
    t = _u(rng, 0.016, 0.025)
    side_mat = pick(rng, {"wood": 7, "steel": 1.5, "plastic": 0.8})
    board_mat = side_mat if rng.random() < 0.8 else pick(rng, {"glass": 2, "wood": 1})
    side_t = {"steel": _u(rng, 0.0015, 0.0025), "plastic": _u(rng, 0.004, 0.007)}.get(side_mat, t)
    parts = [Part("sides", side_mat, [block(x, 0, 0, side_t, d, h) for x in (-w / 2 + side_t / 2, w / 2 - side_t / 2)])]
    inner = w - 2 * side_t
    back_t = 0.0
    if rng.random() < 0.5:
        back_t = _u(rng, 0.003, 0.006)
        parts.append(Part("back", pick(rng, {"wood": 3, "paper": 1}), [block(0, d / 2 - back_t / 2, 0, inner, back_t, h)]))
    levels = int(rng.integers(3, 6))
    plinth = _u(rng, 0.0, 0.08)
    bt = t if board_mat != "glass" else _u(rng, 0.006, 0.01)
    sheet, plastic_t = _u(rng, 0.0015, 0.003), _u(rng, 0.004, 0.007)  # pressed sheet, moulded board
    top_t = {"steel": sheet, "plastic": plastic_t}.get(side_mat, t)
    zs = np.linspace(plinth, h - top_t, levels)
    for i, z in enumerate(zs):
        mat = board_mat if 0 < i < levels - 1 else side_mat  # top and bottom match the carcass
        thick = {"glass": bt, "steel": sheet, "plastic": plastic_t}.get(mat, t)
        parts.append(Part(f"shelf {i + 1}", mat, [block(0, -back_t / 2, float(z), inner, d - back_t, thick)]))
    return ObjectSpec("shelf", parts, {"width": w, "depth": d, "height": h})


def lamp(rng) -> ObjectSpec:
    floor = rng.random() < 0.3
    base_mat = pick(rng, {"stone": 2, "steel": 2, "ceramic": 2.5, "wood": 1.5, "plastic": 1})
    stem_mat = pick(rng, {"steel": 3, "aluminum": 2, "wood": 1})
    shade_mat = pick(rng, {"fabric": 5, "paper": 2, "glass": 2, "plastic": 1})
    parts: list[Part] = []
    if floor:
        base_r, base_h, stem_len = _u(rng, 0.14, 0.2), _u(rng, 0.02, 0.04), _u(rng, 1.3, 1.7)
        if base_mat == "steel":
            base_h = _u(rng, 0.008, 0.015)
    else:
        base_r, base_h, stem_len = _u(rng, 0.06, 0.1), _u(rng, 0.015, 0.03), _u(rng, 0.25, 0.45)
        if base_mat == "steel":
            base_h = _u(rng, 0.006, 0.012)
    pad_h = 0.0
    if rng.random() < 0.25:
        pad_h = _u(rng, 0.002, 0.004)
        parts.append(Part("pad", pick(rng, {"rubber": 2, "fabric": 1, "foam": 1}), [cylinder(0, 0, 0, base_r, pad_h)]))
    if base_mat == "ceramic" and not floor:
        # A ceramic lamp is a closed glazed body rather than a flat plate.
        body_h = _u(rng, 0.15, 0.28)
        wall = _u(rng, 0.004, 0.007)
        parts.insert(0, Part("body", "ceramic", [hollow_frustum((0, 0, pad_h + body_h / 2), base_r, base_r * _u(rng, 0.5, 1.1),
                                                               body_h, wall, wall, wall)], "shell", wall))
        base_h = body_h
    else:
        parts.insert(0, Part("base", base_mat, [cylinder(0, 0, pad_h, base_r, base_h)]))
    stem_r = _u(rng, 0.006, 0.012) if stem_mat != "wood" else _u(rng, 0.012, 0.02)
    z_stem = pad_h + base_h
    if stem_mat == "wood":
        parts.append(Part("stem", stem_mat, [cylinder(0, 0, z_stem, stem_r, stem_len)]))
    else:
        wall = _u(rng, 0.0008, 0.0015)
        parts.append(Part("stem", stem_mat, [tube(0, 0, z_stem, stem_r, stem_len, wall)], "shell", wall))
    top = z_stem + stem_len
    rb = _u(rng, 0.16, 0.25) if floor else _u(rng, 0.11, 0.18)
    rt = rb * _u(rng, 0.55, 0.95)
    sh = rb * _u(rng, 0.9, 1.4)
    wall = {"fabric": (0.0008, 0.0015), "paper": (0.0004, 0.0008), "glass": (0.002, 0.003)}.get(shade_mat, (0.0012, 0.002))
    wall = _u(rng, *wall)
    br = _u(rng, 0.025, 0.035)
    z_shade = top + 2.6 * br + 0.01 - sh  # the shade's top rim clears the bulb by 1 cm
    parts.append(Part("shade", shade_mat, [hollow_frustum((0, 0, z_shade + sh / 2), rb, rt, sh, wall, None, None)],
                      "shell", wall))
    parts.append(Part("bulb", "glass", [Solid(Ellipsoid((0, 0, top + br * 1.3), (br, br, br * 1.3)))]))
    return ObjectSpec("lamp", parts, {"height": z_shade + sh, "shade_diameter": 2 * rb})


def mug(rng) -> ObjectSpec:
    r, h = _u(rng, 0.035, 0.05), _u(rng, 0.08, 0.12)
    rt = r * _u(rng, 1.0, 1.12)
    mat = pick(rng, {"ceramic": 7, "glass": 2, "steel": 1, "plastic": 1})
    wall = {"ceramic": (0.003, 0.006), "glass": (0.0025, 0.004), "steel": (0.0008, 0.0012)}.get(mat, (0.0015, 0.0025))
    wall = _u(rng, *wall)
    z0 = 0.0
    parts: list[Part] = []
    coaster = None
    if rng.random() < 0.3:
        ch = _u(rng, 0.004, 0.008)
        coaster = Part("coaster", pick(rng, {"wood": 2, "rubber": 1, "stone": 1, "foam": 0.5}),
                       [cylinder(0, 0, 0, r + _u(rng, 0.012, 0.02), ch)])
        z0 = ch
    bottom = max(wall, _u(rng, 0.004, 0.008))
    parts.append(Part("body", mat, [hollow_frustum((0, 0, z0 + h / 2), r, rt, h, wall, bottom, None)], "shell", wall))
    # Handle: two stubs and a grip bar on +x, in one piece; the stubs start at the wall.
    hw, s = _u(rng, 0.008, 0.012), _u(rng, 0.007, 0.01)
    ext = _u(rng, 0.018, 0.028)
    bar_x = max(r, rt) + ext
    z1, z2 = z0 + h * _u(rng, 0.15, 0.3), z0 + h * _u(rng, 0.75, 0.88)
    k = (rt - r) / h
    shapes = []
    for z in (z1, z2):
        rz = r + k * (z + s - z0)  # wall radius at the stub's top edge (the widest there)
        shapes.append(block((rz + bar_x - s) / 2, 0, z, bar_x - s - rz, hw, s))
    shapes.append(block(bar_x - s / 2, 0, z1, s, hw, z2 + s - z1))
    hmat = mat if rng.random() < 0.9 else pick(rng, {"wood": 1, "plastic": 1})
    parts.append(Part("handle", hmat, shapes))
    if coaster is not None:
        parts.append(coaster)
    return ObjectSpec("mug", parts, {"height": h, "diameter": 2 * rt})


def bottle(rng) -> ObjectSpec:
    mat = pick(rng, {"glass": 5, "plastic": 4, "aluminum": 1})
    wall = {"glass": (0.002, 0.004), "plastic": (0.0003, 0.0006)}.get(mat, (0.0002, 0.0004))
    wall = _u(rng, *wall)
    r, hb = _u(rng, 0.03, 0.045), _u(rng, 0.12, 0.22)
    rn, hs, hn = _u(rng, 0.011, 0.016), _u(rng, 0.03, 0.06), _u(rng, 0.02, 0.05)
    shapes = [hollow_frustum((0, 0, hb / 2), r, r, hb, wall, wall, wall),
              hollow_frustum((0, 0, hb + hs / 2), r, rn, hs, wall, wall, wall),
              hollow_frustum((0, 0, hb + hs + hn / 2), rn, rn, hn, wall, wall, wall)]
    parts = [Part("bottle", mat, shapes, "shell", wall)]
    ch = _u(rng, 0.015, 0.025)
    parts.append(Part("cap", pick(rng, {"plastic": 5, "aluminum": 2, "steel": 1, "wood": 0.5}),
                      [cylinder(0, 0, hb + hs + hn, rn + 0.001, ch)]))
    if rng.random() < 0.75:
        lt = _u(rng, 0.0005, 0.0008)  # a paper sleeve; thinner films vanish in the depth maps
        lh = hb * _u(rng, 0.35, 0.7)
        z = hb * _u(rng, 0.1, 0.25)
        ro = r + 2e-5 + lt  # the label's inner face clears the bottle wall
        parts.append(Part("label", pick(rng, {"paper": 3, "plastic": 1}),
                          [hollow_frustum((0, 0, z + lh / 2), ro, ro, lh, lt, None, None)], "shell", lt))
    return ObjectSpec("bottle", parts, {"height": hb + hs + hn + ch, "diameter": 2 * r})


def pot(rng) -> ObjectSpec:
    r, h = _u(rng, 0.08, 0.14), _u(rng, 0.08, 0.18)
    mat = pick(rng, {"steel": 5, "aluminum": 3, "ceramic": 1})
    wall = _u(rng, 0.0008, 0.002) if mat != "ceramic" else _u(rng, 0.004, 0.007)
    parts = [Part("pot", mat, [hollow_frustum((0, 0, h / 2), r, r, h, wall, _u(rng, 0.002, 0.005), None)], "shell", wall)]
    lid_mat = pick(rng, {"glass": 3, mat: 2})
    lt = _u(rng, 0.004, 0.006) if lid_mat == "glass" else _u(rng, 0.001, 0.002)
    lr = r + 0.004
    parts.append(Part("lid", lid_mat, [cylinder(0, 0, h, lr, lt, lr * _u(rng, 0.8, 0.95))]))
    knob_mat = pick(rng, {"plastic": 4, "wood": 2, "steel": 1})
    kr = _u(rng, 0.012, 0.02)
    parts.append(Part("knob", knob_mat, [Solid(Ellipsoid((0, 0, h + lt + kr * 0.6), (kr, kr, kr * 0.6)))]))
    hm = pick(rng, {"plastic": 4, "steel": 2, "wood": 1})
    hl, hw, hh = _u(rng, 0.03, 0.05), _u(rng, 0.025, 0.05), _u(rng, 0.012, 0.02)
    z = h * _u(rng, 0.7, 0.85)
    parts.append(Part("handles", hm, [block(sx * (r + hl / 2), 0, z, hl, hw, hh) for sx in (-1, 1)]))
    return ObjectSpec("pot", parts, {"height": h, "diameter": 2 * r})


def planter(rng) -> ObjectSpec:
    rb, h = _u(rng, 0.06, 0.15), _u(rng, 0.1, 0.35)
    rt = rb * _u(rng, 1.1, 1.35)
    mat = pick(rng, {"ceramic": 5, "plastic": 3, "stone": 1.5})
    wall = {"ceramic": (0.006, 0.012), "plastic": (0.002, 0.003)}.get(mat, (0.015, 0.025))
    wall = _u(rng, *wall)
    parts: list[Part] = []
    z0 = 0.0
    if rng.random() < 0.7:
        sh = _u(rng, 0.018, 0.03)
        smat = mat if rng.random() < 0.5 else "plastic"
        sw = _u(rng, 0.003, 0.005)
        parts.append(Part("saucer", smat, [hollow_frustum((0, 0, sh / 2), rb + 0.01, rb + 0.025, sh, sw, sw, None)], "shell", sw))
        z0 = sw  # the pot stands on the saucer floor
    else:  # three pot feet instead of a saucer
        z0 = _u(rng, 0.008, 0.02)
        fr = rb * _u(rng, 0.12, 0.2)
        fm = pick(rng, {mat: 2, "rubber": 1, "wood": 1})
        az = _u(rng, 0, 2 * math.pi)
        parts.append(Part("feet", fm, [cylinder(0.6 * rb * math.cos(az + a), 0.6 * rb * math.sin(az + a), 0, fr, z0)
                                       for a in (0, 2 * math.pi / 3, 4 * math.pi / 3)]))
    parts.insert(0, Part("pot", mat, [hollow_frustum((0, 0, z0 + h / 2), rb, rt, h, wall, max(wall, 0.008), None)], "shell", wall))
    return ObjectSpec("planter", parts, {"height": h, "diameter": 2 * rt})


def crate(rng) -> ObjectSpec:
    """Boxes: a taped cardboard carton, a lidded plastic tub or a wooden keepsake box."""
    variant = pick(rng, {"carton": 3, "tub": 2, "wooden": 1.5})
    if variant == "carton":
        w, d, h = _u(rng, 0.2, 0.6), _u(rng, 0.15, 0.45), _u(rng, 0.12, 0.45)
        wall = _u(rng, 0.003, 0.005)
        parts = [Part("carton", "paper", [hollow_box((0, 0, h / 2), (w, d, h), wall, wall, wall)], "shell", wall)]
        tw, tt = _u(rng, 0.04, 0.05), 0.0005  # thicker than real tape so depth resolves it
        parts.append(Part("tape", "plastic", [block(0, 0, h, tw, d, tt)]))
        return ObjectSpec("box", parts, {"width": w, "depth": d, "height": h})
    if variant == "tub":
        mat, wall = "plastic", _u(rng, 0.0015, 0.003)
        w, d, h = _u(rng, 0.25, 0.6), _u(rng, 0.2, 0.4), _u(rng, 0.12, 0.35)
    else:
        mat, wall = "wood", _u(rng, 0.008, 0.015)
        w, d, h = _u(rng, 0.15, 0.35), _u(rng, 0.1, 0.25), _u(rng, 0.06, 0.15)
    foot_h = 0.0
    parts: list[Part] = []
    if variant == "wooden" and rng.random() < 0.6:
        foot_h = _u(rng, 0.005, 0.01)
        fm = pick(rng, {"rubber": 1, "wood": 1, "fabric": 0.5})
        xs, ys = _corners(w, d, 0.015)
        parts.append(Part("feet", fm, [cylinder(x, y, 0, 0.008, foot_h) for x, y in zip(xs, ys)]))
    body_h = h * 0.8
    parts.insert(0, Part("body", mat, [hollow_box((0, 0, foot_h + body_h / 2), (w, d, body_h), wall, wall, None)], "shell", wall))
    lid_h = h - body_h
    lid_mat = mat if rng.random() < 0.75 else pick(rng, {"plastic": 1, "leather": 1, "glass": 0.5})
    parts.insert(1, Part("lid", lid_mat, [hollow_box((0, 0, foot_h + body_h + lid_h / 2), (w + 0.002, d + 0.002, lid_h),
                                                       wall, None, wall)], "shell", wall))
    if variant == "wooden":
        parts.append(Part("clasp", pick(rng, {"steel": 2, "aluminum": 1}),
                          [block(0, -d / 2 - 0.001 - 0.002, foot_h + body_h - 0.01, 0.02, 0.002, 0.02)]))
    else:
        hl = _u(rng, 0.08, 0.12)
        parts.append(Part("handles", "plastic", [block(sx * (w / 2 + 0.0075), 0, foot_h + body_h * 0.75, 0.015, hl, 0.02)
                                                 for sx in (-1, 1)]))
    return ObjectSpec("box", parts, {"width": w, "depth": d, "height": h})


def sofa(rng) -> ObjectSpec:
    seats = 1 if rng.random() < 0.4 else int(rng.integers(2, 4))
    arm_w = _u(rng, 0.1, 0.2)
    w = seats * _u(rng, 0.55, 0.65) + 2 * arm_w
    d, seat_h, hgt = _u(rng, 0.8, 0.95), _u(rng, 0.4, 0.46), _u(rng, 0.75, 0.9)
    cover = pick(rng, {"fabric": 5, "leather": 2.5})
    leg_mat = pick(rng, {"wood": 4, "steel": 1.5, "plastic": 1})
    leg_h = _u(rng, 0.06, 0.15)
    base_h = _u(rng, 0.15, 0.22)
    cush_h = seat_h - leg_h - base_h
    back_d = _u(rng, 0.15, 0.22)
    arm_h = _u(rng, 0.55, 0.68)
    inner = w - 2 * arm_w
    xs, ys = _corners(w, d, 0.05)
    legs, _ = _legs(rng, leg_mat, xs, ys, 0.0, leg_h, size=_u(rng, 0.035, 0.05))
    arms = [upholstered(cover, rng, (sx * (w / 2 - arm_w / 2), 0, leg_h + (arm_h - leg_h) / 2),
                        (arm_w, d, arm_h - leg_h)) for sx in (-1, 1)]
    parts = [_cushion("base", cover, rng, 0, 0, leg_h, inner, d, base_h),
             _cushion("seat cushion", cover, rng, 0, -back_d / 2, leg_h + base_h, inner, d - back_d, cush_h),
             _cushion("back", cover, rng, 0, d / 2 - back_d / 2, leg_h + base_h, inner, back_d, hgt - leg_h - base_h),
             Part("arms", cover, [a[0] for a in arms], arms[0][1], arms[0][2]),
             legs]
    return ObjectSpec("sofa", parts, {"width": w, "depth": d, "height": hgt})


def sponge(rng) -> ObjectSpec:
    w, d, h = _u(rng, 0.07, 0.12), _u(rng, 0.045, 0.07), _u(rng, 0.02, 0.035)
    layer = _u(rng, 0.004, 0.009)
    parts = [Part("sponge", "foam", [block(0, 0, 0, w, d, h)]),
             Part("scourer", pick(rng, {"plastic": 2, "fabric": 1}), [block(0, 0, h, w, d, layer)])]
    return ObjectSpec("sponge", parts, {"width": w, "depth": d, "height": h + layer})


def vase(rng) -> ObjectSpec:
    mat = pick(rng, {"ceramic": 5, "glass": 4, "stone": 1})
    rb, h = _u(rng, 0.04, 0.09), _u(rng, 0.15, 0.4)
    rt = rb * _u(rng, 0.7, 1.6)
    wall = {"glass": (0.002, 0.004), "stone": (0.008, 0.015)}.get(mat, (0.004, 0.007))
    wall = _u(rng, *wall)
    foot_mat = mat if rng.random() < 0.6 else pick(rng, {"wood": 2, "stone": 1, "steel": 1})
    fh = _u(rng, 0.003, 0.006) if foot_mat == "steel" else _u(rng, 0.01, 0.025)
    parts = [Part("vase", mat, [hollow_frustum((0, 0, fh + h / 2), rb, rt, h, wall, max(wall, 0.006), None)], "shell", wall),
             Part("foot", foot_mat, [cylinder(0, 0, 0, rb * _u(rng, 0.7, 1.0), fh)])]
    return ObjectSpec("vase", parts, {"height": h + fh, "diameter": 2 * max(rb, rt)})


# Name -> (builder, weight): household furniture and tableware in rough proportion.
TEMPLATES: dict[str, tuple[Callable[[np.random.Generator], ObjectSpec], float]] = {
    "chair": (chair, 3.0), "table": (table, 2.5), "stool": (stool, 1.5), "shelf": (shelf, 1.5),
    "lamp": (lamp, 2.0), "mug": (mug, 2.0), "bottle": (bottle, 2.0), "pot": (pot, 1.5),
    "planter": (planter, 1.0), "box": (crate, 1.5), "sofa": (sofa, 1.0), "sponge": (sponge, 0.7),
    "vase": (vase, 1.0),
}


def make_object(rng: np.random.Generator, template: str | None = None) -> ObjectSpec:
    """Draw one object (a random template unless ``template`` is given)."""
    if template is None:
        template = pick(rng, {k: w for k, (_, w) in TEMPLATES.items()})
    spec = TEMPLATES[template][0](rng)
    if not 2 <= len(spec.parts) <= 7:
        raise AssertionError(f"template {template} built {len(spec.parts)} parts")
    return spec
