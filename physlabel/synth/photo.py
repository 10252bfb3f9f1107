"""`--background photo`: the object photographed in a room instead of on a backdrop.

A floor (wooden planks, tiles, a rug, a tabletop or concrete) and walls (paint or
wallpaper, with frames and posters) around the object, other objects on the floor
(clutter, and occluders placed between a camera and the object), two or three lights of
different colour temperatures with soft shadows (shadow maps with percentage-closer
filtering) and contact shadows (ambient occlusion from shadow maps of the sky), specular
highlights and glossy reflections of the room and a window, then a camera: white balance
that only partly corrects the lights, auto exposure (highlights may clip), lens blur and
depth of field, signal-dependent sensor noise and JPEG compression.

Ground truth stays exact: part ids and the object's own depth are those of the ray cast
(occluded pixels are not the object's), in gt/. The view's depth map is the whole scene's,
as an RGB-D camera would give.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from PIL import Image

from physlabel.synth.appearance import Look, albedo, fbm, sample_look, value_noise
from physlabel.synth.cameras import Camera, pixel_rays
from physlabel.synth.geometry import Box, Ellipsoid, Frustum, Solid, frame_from_z
from physlabel.synth.render import cast, object_shapes, surface
from physlabel.synth.templates import ObjectSpec

# Blackbody colour (display RGB, normalised to luminance 1) of the colour temperatures used.
_KELVIN = ((2700, (1.0, 0.70, 0.42)), (3500, (1.0, 0.80, 0.60)), (4500, (1.0, 0.90, 0.79)),
           (5500, (1.0, 0.96, 0.92)), (6500, (0.95, 0.97, 1.0)), (8000, (0.84, 0.90, 1.0)))
FLOORS = ("planks", "tiles", "rug", "tabletop", "concrete")


def kelvin_rgb(kelvin: float) -> np.ndarray:
    ks = np.array([k for k, _ in _KELVIN], float)
    cs = np.array([c for _, c in _KELVIN], float)
    c = np.array([np.interp(kelvin, ks, cs[:, i]) for i in range(3)])
    return c / (0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2])


def _basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = frame_from_z(direction)
    return R[:, 0], R[:, 1]


class ShadowMap:
    """Orthographic depth map of ``shapes`` seen from ``direction`` (unit, towards the
    light) over a square of half side ``extent`` around ``centre``; ``lit`` looks points up
    with percentage-closer filtering over a disc of ``soft`` map pixels (soft shadows)."""

    _DISC = np.array([(0, 0)] + [(math.cos(a) * r, math.sin(a) * r) for r, n in ((0.5, 4), (1.0, 7))
                                 for a in np.linspace(0, 2 * math.pi, n, endpoint=False) + r])

    def __init__(self, shapes, direction, centre, extent: float, res: int, soft: float):
        self.d = np.asarray(direction, float) / np.linalg.norm(direction)
        self.u, self.v = _basis(self.d)
        self.c, self.extent, self.res, self.soft = np.asarray(centre, float), extent, res, soft
        self.far = 4 * extent
        g = (np.arange(res) + 0.5) / res * 2 * extent - extent
        s, t = np.meshgrid(g, g)
        o = self.c + s.reshape(-1, 1) * self.u + t.reshape(-1, 1) * self.v + self.far * self.d
        dirs = np.broadcast_to(-self.d, o.shape)
        depth = np.full(len(o), np.inf)
        with np.errstate(invalid="ignore", over="ignore"):  # rays parallel to a face: inf x 0
            for _, shape in shapes:
                hit, _ = shape.first_hit(o, dirs)
                depth = np.minimum(depth, hit)
        self.map = depth.reshape(res, res)
        self.bias = 3 * (2 * extent / res)
        # nearest occluder anywhere under the filter disc: points nearer the light than that
        # are fully lit without the per-sample lookups (most of the room)
        r = int(math.ceil(soft)) + 1
        near = np.where(np.isfinite(self.map), self.map, 1e9).astype(np.float32)
        self.near = cv2.erode(near, cv2.getStructuringElement(cv2.MORPH_RECT, (2 * r + 1, 2 * r + 1)))

    def lit(self, p: np.ndarray) -> np.ndarray:
        """Fraction (N,) of the light that reaches points ``p`` (N, 3)."""
        q = p - self.c
        px = (q @ self.u + self.extent) / (2 * self.extent) * self.res - 0.5
        py = (q @ self.v + self.extent) / (2 * self.extent) * self.res - 0.5
        dist = self.far - q @ self.d
        out = np.ones(len(p))
        cx, cy = np.round(px).astype(np.int64), np.round(py).astype(np.int64)
        inside = (cx >= 0) & (cx < self.res) & (cy >= 0) & (cy < self.res)
        todo = np.flatnonzero(inside)
        todo = todo[self.near[cy[todo], cx[todo]] < dist[todo] - self.bias]
        if not len(todo):
            return out
        px, py, dist = px[todo], py[todo], dist[todo] - self.bias
        acc = np.zeros(len(todo))
        for dx, dy in self._DISC:
            ix = np.clip(np.round(px + dx * self.soft).astype(np.int64), 0, self.res - 1)
            iy = np.clip(np.round(py + dy * self.soft).astype(np.int64), 0, self.res - 1)
            acc += self.map[iy, ix] >= dist
        out[todo] = acc / len(self._DISC)
        return out


@dataclass
class Light:
    direction: np.ndarray  # unit, towards the light
    colour: np.ndarray  # (3,) display RGB x intensity
    shadows: ShadowMap


@dataclass
class Scene:
    """Everything of one object's photo shoot that is the same in all views."""

    lights: list[Light]
    sky: list[ShadowMap]  # ambient occlusion: shadow maps from the upper hemisphere
    ambient: np.ndarray  # (3,) colour of the light from the room
    floor: Look
    floor_kind: str
    floor_frame: tuple[np.ndarray, np.ndarray]
    seam: float  # plank / tile size (m)
    wall: Look
    wall_kind: str
    room: tuple[float, float, float, float, float]  # x0, x1, y0, y1, ceiling (m)
    posters: list[tuple[int, float, float, float, float, np.ndarray]]  # wall, a0, a1, z0, z1, colour
    window: np.ndarray  # unit direction of a bright window (glossy reflections)
    clutter: list  # [(pid, Shape)] other objects, pid > object parts
    clutter_looks: dict[int, Look]
    white: np.ndarray  # (3,) white balance gain of the camera
    camera: dict = field(default_factory=dict)  # blur, depth of field, noise, jpeg (per object)

    def info(self) -> dict:
        return {"floor": self.floor_kind, "wall": self.wall_kind,
                "lights": [{"direction": [round(float(v), 4) for v in l.direction],
                            "colour": [round(float(v), 4) for v in l.colour]} for l in self.lights],
                "clutter_objects": len(self.clutter), **self.camera}


def _clutter_shape(rng, x: float, y: float, size: float, height: float):
    kind = int(rng.integers(0, 3))
    if kind == 0:
        R = frame_from_z(np.array([0.0, 0.0, 1.0]))
        a = rng.uniform(0, math.pi)
        R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]]) @ R
        return Solid(Box((x, y, height / 2), (size / 2, size * rng.uniform(0.4, 1.0) / 2, height / 2), R))
    if kind == 1:
        r = size / 2
        return Solid(Frustum((x, y, height / 2), r, r * rng.uniform(0.6, 1.1), height))
    r = min(size, height) / 2
    return Solid(Ellipsoid((x, y, r), (r, r, r)))


def make_scene(rng: np.random.Generator, spec: ObjectSpec, cams: list[Camera], key_light: np.ndarray,
               texel: float) -> Scene:
    size_px = cams[0].width
    key_res, sky_res = int(np.clip(size_px // 2, 48, 128)), int(np.clip(size_px // 4, 24, 64))
    lo, hi = spec.bounds()
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2)
    foot = float(np.hypot(*(hi - lo)[:2]) / 2)
    height = float(hi[2])
    size = max(float((hi - lo)[:2].max()), 0.05)
    n_parts = len(spec.parts)
    # other objects: occluders between a camera and the object, clutter further away
    clutter, looks = [], {}
    materials = ("wood", "plastic", "ceramic", "glass", "fabric", "paper", "steel", "stone")
    places = []
    if rng.random() < 0.7:
        cam = cams[int(rng.integers(len(cams)))]
        to_cam = cam.center[:2] - centre[:2]
        to_cam /= max(np.linalg.norm(to_cam), 1e-9)
        side = np.array([-to_cam[1], to_cam[0]]) * rng.uniform(-0.5, 0.5) * foot
        s = rng.uniform(0.25, 0.45) * size
        places.append((centre[:2] + to_cam * (foot + 0.6 * s + 0.02 * size) + side, s,
                       rng.uniform(0.2, 0.5) * max(height, 0.05)))
    for _ in range(int(rng.integers(2, 6))):
        a = rng.uniform(0, 2 * math.pi)
        s = rng.uniform(0.2, 0.7) * size
        d = foot + s + rng.uniform(0.3, 1.6) * radius
        places.append((centre[:2] + d * np.array([math.cos(a), math.sin(a)]), s,
                       rng.uniform(0.3, 1.0) * max(height, 0.05)))
    for k, (xy, s, h) in enumerate(places):
        pid = n_parts + 1 + k
        clutter.append((pid, _clutter_shape(rng, float(xy[0]), float(xy[1]), s, h)))
        looks[pid] = sample_look(materials[int(rng.integers(len(materials)))], rng, texel)
    shapes = object_shapes(spec) + clutter
    extent = 1.6 * radius + 0.6 * size
    # lights: the key light of the clean corpus, a fill and sometimes a rim, each its own temperature
    temps = rng.uniform(2700, 7500, 3)
    dirs = [key_light]
    for _ in range(2):
        az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(20, 65))
        dirs.append(np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]))
    power = [rng.uniform(0.65, 0.85), rng.uniform(0.2, 0.4), rng.uniform(0.15, 0.35) if rng.random() < 0.5 else 0.0]
    lights = []
    for d, t, pw in zip(dirs, temps, power):
        if pw > 0:
            soft = rng.uniform(1.0, 3.5)
            lights.append(Light(d, kelvin_rgb(t) * pw, ShadowMap(shapes, d, centre, extent, key_res, soft * key_res / 128)))
    sky = [ShadowMap(shapes, np.array([math.cos(a) * 0.6, math.sin(a) * 0.6, 0.8]), centre, extent, sky_res, 2.5 * sky_res / 64)
           for a in np.linspace(0, 2 * math.pi, 2, endpoint=False)]
    sky.append(ShadowMap(shapes, np.array([0.0, 0.0, 1.0]), centre, extent, sky_res, 2.5 * sky_res / 64))
    ambient = kelvin_rgb(rng.uniform(4000, 9000)) * rng.uniform(0.25, 0.4)
    # the room
    kind = FLOORS[int(rng.integers(len(FLOORS)))]
    floor_material = {"planks": "wood", "tabletop": ("wood", "stone", "plastic")[int(rng.integers(3))],
                      "tiles": ("stone", "ceramic")[int(rng.integers(2))], "rug": "fabric",
                      "concrete": "stone"}[kind]
    floor = sample_look(floor_material, rng, texel)
    if kind == "concrete":
        floor = Look("granite", np.array([0.55, 0.55, 0.53]) * rng.uniform(0.8, 1.2), floor.seed, texel,
                     spec=0.05, shininess=10, params={"size": 0.004})
    a = rng.uniform(0, math.pi)
    floor_frame = (np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0]),
                   np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]]))
    seam = float(np.clip(rng.uniform(0.8, 1.6) * max(0.12, 0.4 * size), 0.06, 0.6))
    wall_kind = "wallpaper" if rng.random() < 0.35 else "paint"
    wall = Look("smooth", np.clip(np.array([0.9, 0.88, 0.84]) * rng.uniform(0.7, 1.05) + rng.uniform(-0.08, 0.08, 3), 0, 1),
                int(rng.integers(0, 2**31)), texel, spec=0.03, shininess=5,
                params={"noise": 0.04, "stripe": rng.uniform(0.05, 0.15) * max(1.0, size), "contrast": rng.uniform(0.05, 0.2)})
    cam_dist = float(max(np.linalg.norm(c.center[:2] - centre[:2]) for c in cams))
    half = cam_dist * rng.uniform(1.3, 2.5, 4) + 0.2
    room = (centre[0] - half[0], centre[0] + half[1], centre[1] - half[2], centre[1] + half[3],
            max(2.5, 3 * height, float(max(c.center[2] for c in cams)) * 1.5))
    posters = []
    for _ in range(int(rng.integers(0, 4))):
        w = int(rng.integers(4))
        a0 = rng.uniform(-0.9, 0.7) * max(half)
        z0 = rng.uniform(0.1, 0.8) * room[4] * 0.5
        posters.append((w, a0, a0 + rng.uniform(0.15, 0.6) * max(half), z0, z0 + rng.uniform(0.1, 0.4) * room[4] * 0.5,
                        np.clip(rng.uniform(0.1, 0.9, 3), 0, 1)))
    waz = rng.uniform(0, 2 * math.pi)
    window = np.array([math.cos(waz) * 0.7, math.sin(waz) * 0.7, 0.714])
    mean_light = sum(l.colour for l in lights) / sum(float(l.colour.mean()) for l in lights)
    white = 1.0 / (rng.uniform(0.5, 0.9) * mean_light + (1 - rng.uniform(0.5, 0.9)))
    camera = {"blur_px": round(float(rng.uniform(0.2, 0.8)), 3), "depth_of_field": round(float(rng.uniform(0.5, 3.0)), 3),
              "noise": round(float(rng.uniform(2e-4, 1.5e-3)), 6), "read_noise": round(float(rng.uniform(4e-6, 6e-5)), 7),
              "jpeg_quality": int(rng.integers(72, 94)), "exposure_percentile": round(float(rng.uniform(96.5, 99.5)), 2)}
    return Scene(lights, sky, ambient, floor, kind, floor_frame, seam, wall, wall_kind, room, posters, window,
                 clutter, looks, white / white.max() * 1.0, camera)


def _room_hit(scene: Scene, o: np.ndarray, d: np.ndarray):
    """Nearest room surface along rays d from o: (t, surface: 0 floor, 1-4 walls, 5 ceiling,
    world point, normal)."""
    x0, x1, y0, y1, top = scene.room
    with np.errstate(divide="ignore", invalid="ignore"):
        cand = np.stack([np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf),
                         np.where(d[:, 0] < 0, (x0 - o[0]) / d[:, 0], np.inf),
                         np.where(d[:, 0] > 0, (x1 - o[0]) / d[:, 0], np.inf),
                         np.where(d[:, 1] < 0, (y0 - o[1]) / d[:, 1], np.inf),
                         np.where(d[:, 1] > 0, (y1 - o[1]) / d[:, 1], np.inf),
                         np.where(d[:, 2] > 0, (top - o[2]) / d[:, 2], np.inf)])
    cand = np.where(cand > 0, cand, np.inf)
    surf = np.argmin(cand, axis=0)
    t = cand[surf, np.arange(len(d))]
    p = o + t[:, None] * d
    normals = np.array([[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, -1]], float)
    return t, surf, p, normals[surf]


def _room_albedo(scene: Scene, surf: np.ndarray, p: np.ndarray) -> np.ndarray:
    out = np.zeros((len(p), 3))
    floor = surf == 0
    if floor.any():
        origin, M = scene.floor_frame
        q = (p[floor] - origin) @ M
        alb = albedo(scene.floor, q)
        s = scene.seam
        if scene.floor_kind == "planks":  # boards of one width, staggered ends, a tint each
            row = np.floor(q[:, 1] / s)
            along = q[:, 0] / (4 * s) + 0.37 * row
            board = row * 7 + np.floor(along)
            tint = 0.85 + 0.3 * value_noise(np.stack([board, row, np.zeros_like(row)], 1) + 0.5, scene.floor.seed + 9)
            seam = (np.abs(q[:, 1] / s - row - 0.5) > 0.47) | (np.abs(along - np.floor(along) - 0.5) > 0.495)
            alb = alb * (tint * np.where(seam, 0.45, 1.0))[:, None]
        elif scene.floor_kind == "tiles":
            fx, fy = q[:, 0] / s, q[:, 1] / s
            grout = (np.abs(fx - np.floor(fx) - 0.5) > 0.47) | (np.abs(fy - np.floor(fy) - 0.5) > 0.47)
            tint = 0.9 + 0.2 * value_noise(np.stack([np.floor(fx), np.floor(fy), np.zeros_like(fx)], 1) + 0.5, scene.floor.seed)
            alb = np.where(grout[:, None], np.array([0.62, 0.6, 0.56]), alb * tint[:, None])
        out[floor] = alb
    wall = ~floor
    if wall.any():
        pw, sw = p[wall], surf[wall]
        along = np.where(sw <= 2, pw[:, 1], pw[:, 0])  # position along the wall
        q = np.stack([along, pw[:, 2], np.zeros(len(pw))], 1)
        alb = albedo(scene.wall, q)
        if scene.wall_kind == "wallpaper":
            st = scene.wall.params["stripe"]
            stripe = 0.5 + 0.5 * np.sin(2 * math.pi * along / st)
            alb = alb * (1 - scene.wall.params["contrast"] * stripe)[:, None]
        alb = np.where((sw == 5)[:, None], 0.9, alb)
        for w, a0, a1, z0, z1, colour in scene.posters:
            on = (sw == w + 1) & (along >= a0) & (along <= a1) & (pw[:, 2] >= z0) & (pw[:, 2] <= z1)
            frame = on & ((along - a0 < 0.04 * (a1 - a0) + 0.01) | (a1 - along < 0.04 * (a1 - a0) + 0.01)
                          | (pw[:, 2] - z0 < 0.01 + 0.04 * (z1 - z0)) | (z1 - pw[:, 2] < 0.01 + 0.04 * (z1 - z0)))
            pattern = 0.75 + 0.25 * fbm(q[on] * np.array([6, 6, 1]) / max(a1 - a0, 0.05), scene.wall.seed + w, 2)
            alb[on] = colour * pattern[:, None]
            alb[frame] = 0.15
        out[wall] = alb
    return out


def _env(scene: Scene, r: np.ndarray, floor_colour: np.ndarray, wall_colour: np.ndarray) -> np.ndarray:
    """What glossy surfaces reflect along ``r``: the floor below, the walls around, a window."""
    z = r[:, 2:3]
    base = np.where(z < 0, floor_colour * 0.5, wall_colour * (0.55 + 0.35 * np.clip(z, 0, 1)))
    win = np.clip((r @ scene.window - 0.93) / 0.04, 0, 1)[:, None] * 2.5
    return base + win


def _shade(scene: Scene, look: Look, alb, n, view, p, behind, floor_colour, wall_colour, ao_extra=None):
    """Shaded colour under the scene's lights with shadows, ambient occlusion, highlights and
    room reflections (the clean corpus's Blinn-Phong and Fresnel model, several lights)."""
    ndv = np.clip(np.sum(n * view, axis=1), 0, 1)
    sky = np.mean([s.lit(p + n * s.bias) for s in scene.sky], axis=0)
    if ao_extra is not None:
        sky = sky * ao_extra
    ambient = (0.45 + 0.2 * n[:, 2:3] + 0.15 * ndv[:, None]) * scene.ambient * (0.25 + 0.75 * sky[:, None])
    direct = np.zeros_like(alb)
    spec = np.zeros_like(alb)
    for light in scene.lights:
        lit = light.shadows.lit(p + n * light.shadows.bias)
        ndl = np.clip(n @ light.direction, 0, None)
        h = light.direction[None, :] + view
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        s = look.spec * np.clip(np.sum(n * h, axis=1), 0, None) ** look.shininess * (ndl > 0)
        direct += (ndl * lit)[:, None] * light.colour
        spec += (s * lit)[:, None] * light.colour
    r = 2 * ndv[:, None] * n - view
    env = _env(scene, r, floor_colour, wall_colour) * (0.5 + 0.5 * sky[:, None])
    fres = (0.04 + 0.96 * (1 - ndv) ** 5)[:, None]
    diffuse = alb * (ambient + direct)
    if look.family == "glass":
        op = look.params["opacity"]
        col = (1 - op) * behind * alb * (0.85 + 0.15 * ndv[:, None]) + op * diffuse * 0.8
        return col * (1 - fres) + fres * env * 0.9 + look.reflect * 0.15 * env + spec
    metal = look.metal
    col = (1 - metal) * diffuse + metal * alb * (0.15 + 0.8 * env + 0.3 * direct)
    col = col + look.reflect * fres * env
    return col + spec * ((1 - metal) + metal * alb)


@dataclass
class PhotoView:
    jpeg: bytes  # the photo as the camera stores it (RGB, no alpha)
    parts: np.ndarray  # uint8 object part ids of the visible pixels, 0 = not the object
    object_depth: np.ndarray  # float32, the object's visible surface, 0 elsewhere
    scene_depth: np.ndarray  # float32, every pixel (floor, walls, other objects)


def render_photo(spec: ObjectSpec, looks: list[Look], frames, cam: Camera, scene: Scene,
                 rng: np.random.Generator) -> PhotoView:
    W, H = cam.width, cam.height
    dirs = pixel_rays(cam)
    o = cam.center
    n_parts = len(spec.parts)
    shapes = object_shapes(spec) + scene.clutter
    depth, part, shape_of, which = cast(shapes, cam, dirs)
    t_room, surf, p_room, n_room = _room_hit(scene, o, dirs)
    room_alb = _room_albedo(scene, surf, p_room)
    floor_colour = np.median(room_alb[surf == 0], axis=0) if (surf == 0).any() else np.full(3, 0.5)
    wall_colour = np.median(room_alb[surf > 0], axis=0) if (surf > 0).any() else np.full(3, 0.8)
    view_room = -dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    rgb = np.zeros((W * H, 3))
    # the room: the floor as a matte or varnished surface, the walls as paint
    for is_floor, look in ((True, scene.floor), (False, scene.wall)):
        rows = np.flatnonzero((surf == 0) == is_floor)
        if len(rows):
            rgb[rows] = _shade(scene, look, room_alb[rows], n_room[rows], view_room[rows], p_room[rows],
                               room_alb[rows], floor_colour, wall_colour)
    behind = rgb.copy()
    if (part > 0).any():
        hit, p, n, view, by_part = surface(shapes, cam, dirs, depth, part, shape_of, which)
        for pid, rows in by_part:
            if pid <= n_parts:
                origin, M = frames[pid - 1]
                look = looks[pid - 1]
                q = (p[rows] - origin) @ M
            else:
                look = scene.clutter_looks[pid]
                q = p[rows]
            alb = albedo(look, q)
            rgb[hit[rows]] = _shade(scene, look, alb, n[rows], view[rows], p[rows], behind[hit[rows]],
                                    floor_colour, wall_colour)
    depth_all = np.where(part > 0, depth, t_room)
    img = _camera(rgb.reshape(H, W, 3) * scene.white, depth_all.reshape(H, W), part.reshape(H, W), n_parts, scene, rng)
    obj = (part > 0) & (part <= n_parts)
    parts = np.where(obj, part, 0).astype(np.uint8).reshape(H, W)
    object_depth = np.where(obj, depth, 0).astype(np.float32).reshape(H, W)
    scene_depth = np.where(np.isfinite(depth_all), depth_all, 0).astype(np.float32).reshape(H, W)
    return PhotoView(img, parts, object_depth, scene_depth)


def _camera(rgb: np.ndarray, depth: np.ndarray, part: np.ndarray, n_parts: int, scene: Scene,
            rng: np.random.Generator) -> bytes:
    """Exposure, lens blur and depth of field, sensor noise, JPEG: the stored photo."""
    cam = scene.camera
    gain = 0.93 / max(float(np.percentile(rgb.max(axis=2), cam["exposure_percentile"])), 1e-3)
    img = np.clip(rgb * np.clip(gain, 0.6, 2.5), 0, 1).astype(np.float32)
    # depth of field: focused on the object; out-of-focus blur grows with |1 - focus / depth|
    obj = (part > 0) & (part <= n_parts)
    focus = float(np.median(depth[obj])) if obj.any() else float(np.median(depth))
    coc = cam["depth_of_field"] * np.abs(1 - focus / np.maximum(depth, 1e-6))
    coc = np.clip(coc, 0, 3.0)
    levels = [img] + [cv2.GaussianBlur(img, (0, 0), s) for s in (1.0, 2.0, 3.0)]
    w = np.clip(coc, 0, 2.999)
    lo = np.floor(w).astype(int)
    frac = (w - lo)[..., None]
    stack = np.stack(levels)
    rows, cols = np.indices(w.shape)
    img = (1 - frac) * stack[lo, rows, cols] + frac * stack[lo + 1, rows, cols]
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), cam["blur_px"])
    sigma = np.sqrt(cam["noise"] * np.clip(img, 0, 1) + cam["read_noise"])
    img = np.clip(img + sigma * rng.standard_normal(img.shape), 0, 1)
    out = io.BytesIO()
    Image.fromarray(np.round(img * 255).astype(np.uint8), "RGB").save(out, format="JPEG", quality=cam["jpeg_quality"])
    return out.getvalue()
