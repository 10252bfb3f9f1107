"""Procedural appearance: per-material solid textures, shading and backgrounds.

Textures are *solid* (a function of the 3-D point in the part's own frame), so a surface
point has the same albedo in every view. Feature sizes are real lengths (m) but never
finer than ~2.5 pixel footprints of the object (``texel``), which keeps them visible and
free of aliasing at any object size. Colours are display values in [0, 1].

The statistics are meant to be learnable but overlapping: wood can be painted, steel can
be painted or dark, plastic takes any colour (brown and grey included), stone and ceramic
share whites, fabric and leather share browns.
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

# ----------------------------------------------------------------------------- noise
_M1, _M2, _M3, _M4 = (np.uint64(v) for v in (0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9,
                                             0x94D049BB133111EB, 0xD6E8FEB86659FD93))


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix.astype(np.uint64) * _M1) ^ (iy.astype(np.uint64) * _M2) ^ (iz.astype(np.uint64) * _M3)
    h ^= np.uint64(((seed & 0xFFFFFFFF) * int(_M4)) & 0xFFFFFFFFFFFFFFFF)  # Python ints: no overflow warning
    h ^= h >> np.uint64(31)
    h *= _M2
    h ^= h >> np.uint64(29)
    return (h >> np.uint64(40)).astype(np.float64) / float(1 << 24)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] at points ``p`` (N, 3) given in lattice units."""
    f = np.floor(p)
    i = f.astype(np.int64)
    w = p - f
    w = w * w * (3 - 2 * w)
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1 - w[:, 0]
        for dy in (0, 1):
            wy = w[:, 1] if dy else 1 - w[:, 1]
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1 - w[:, 2]
                out += wx * wy * wz * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def fbm(p: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value noise, roughly in [0, 1]."""
    total, amp, norm = np.zeros(len(p)), 1.0, 0.0
    for o in range(octaves):
        total += amp * value_noise(p * (2.0 ** o), seed + 101 * o)
        norm += amp
        amp *= 0.5
    return total / norm


# ----------------------------------------------------------------------------- looks
@dataclass
class Look:
    """How one part appears: texture family, colours and shading constants."""

    family: str
    base: np.ndarray  # (3,) albedo
    seed: int
    texel: float  # pixel footprint on the object (m)
    spec: float = 0.1  # highlight strength
    shininess: float = 20.0  # Blinn-Phong exponent
    metal: float = 0.0  # 0 dielectric .. 1 mirror-like metal tinted by the albedo
    reflect: float = 0.0  # Fresnel environment reflection of a glaze or varnish
    params: dict = field(default_factory=dict)

    def period(self, metres: float, pixels: float = 2.5) -> float:
        """A feature length (m), never finer than ``pixels`` pixel footprints."""
        return max(metres, pixels * self.texel)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


def _jitter(rng, c, amount=0.04) -> np.ndarray:
    return np.clip(np.asarray(c, float) + rng.uniform(-amount, amount, 3), 0, 1)


def _any_colour(rng, s=(0.3, 0.9), v=(0.3, 0.95)) -> np.ndarray:
    return _hsv(rng.random(), rng.uniform(*s), rng.uniform(*v))


def sample_look(material: str, rng: np.random.Generator, texel: float) -> Look:
    """Draw the appearance of a part made of ``material`` (vocabulary name)."""
    seed = int(rng.integers(0, 2**31))
    L = lambda fam, base, **kw: Look(fam, np.asarray(base, float), seed, texel, **kw)  # noqa: E731
    r = rng.random()
    if material == "wood":
        if r < 0.15:  # painted or stained wood: grain shows faintly through the colour
            return L("wood", _any_colour(rng, (0.1, 0.6), (0.3, 0.9)), spec=0.15, shininess=25,
                     reflect=0.05, params={"contrast": 0.08, "ring": rng.uniform(0.003, 0.008)})
        tone = [(0.80, 0.63, 0.42), (0.68, 0.50, 0.31), (0.40, 0.26, 0.16), (0.60, 0.34, 0.21),
                (0.86, 0.76, 0.60)][int(rng.integers(0, 5))]
        return L("wood", _jitter(rng, tone, 0.05), spec=rng.uniform(0.03, 0.2), shininess=18,
                 reflect=rng.uniform(0, 0.08), params={"contrast": rng.uniform(0.15, 0.35),
                                                        "ring": rng.uniform(0.003, 0.009)})
    if material == "steel":
        if r < 0.35:  # powder-coated
            c = [(0.07, 0.07, 0.08), (0.88, 0.88, 0.86)][int(rng.integers(0, 2))] if rng.random() < 0.7 \
                else _any_colour(rng, (0.3, 0.8), (0.3, 0.8))
            return L("brushed", _jitter(rng, c, 0.02), spec=0.35, shininess=35, metal=0.15, reflect=0.08,
                     params={"streak": 0.04})
        return L("brushed", _jitter(rng, (0.58, 0.59, 0.61), 0.05), spec=0.8, shininess=60, metal=0.85,
                 params={"streak": rng.uniform(0.06, 0.15)})
    if material == "aluminum":
        if r < 0.2:  # anodised
            return L("brushed", _any_colour(rng, (0.2, 0.5), (0.5, 0.8)), spec=0.6, shininess=40, metal=0.6,
                     params={"streak": 0.05})
        return L("brushed", _jitter(rng, (0.78, 0.79, 0.82), 0.04), spec=0.6, shininess=30, metal=0.7,
                 params={"streak": rng.uniform(0.04, 0.1)})
    if material == "plastic":
        c = _any_colour(rng) if r < 0.7 else _jitter(rng, [(0.95, 0.95, 0.94), (0.1, 0.1, 0.1),
                                                          (0.5, 0.5, 0.5)][int(rng.integers(0, 3))], 0.03)
        return L("smooth", c, spec=rng.uniform(0.2, 0.5), shininess=rng.uniform(25, 80), reflect=0.08,
                 params={"noise": 0.03})
    if material == "rubber":
        c = _jitter(rng, (0.09, 0.09, 0.09), 0.05) if r < 0.8 else _any_colour(rng, (0.2, 0.5), (0.2, 0.5))
        return L("speckle", c, spec=0.05, shininess=6, params={"noise": 0.12, "size": 0.0008})
    if material == "foam":
        tone = [(0.92, 0.86, 0.55), (0.8, 0.8, 0.78), (0.55, 0.7, 0.85), (0.6, 0.8, 0.55),
                (0.9, 0.6, 0.65)][int(rng.integers(0, 5))]
        return L("pores", _jitter(rng, tone, 0.05), spec=0.02, shininess=4,
                 params={"size": rng.uniform(0.0008, 0.002)})
    if material == "fabric":
        return L("weave", _any_colour(rng, (0.05, 0.6), (0.25, 0.85)), spec=0.03, shininess=4,
                 params={"period": rng.uniform(0.0015, 0.004)})
    if material == "leather":
        tone = [(0.35, 0.2, 0.1), (0.08, 0.07, 0.06), (0.6, 0.42, 0.25), (0.38, 0.1, 0.1),
                (0.85, 0.8, 0.7)][int(rng.integers(0, 5))]
        return L("grain", _jitter(rng, tone, 0.04), spec=0.25, shininess=15, reflect=0.05,
                 params={"size": rng.uniform(0.001, 0.003)})
    if material == "glass":
        tone = [(0.88, 0.95, 0.92), (0.72, 0.86, 0.95), (0.78, 0.55, 0.25), (0.55, 0.56, 0.6),
                (0.6, 0.85, 0.6)][int(rng.integers(0, 5))]
        frosted = rng.random() < 0.2  # frosted glass scatters: less see-through, matte
        return L("glass", _jitter(rng, tone, 0.03), spec=0.2 if frosted else 1.0,
                 shininess=12 if frosted else 200, reflect=0.3,
                 params={"opacity": rng.uniform(0.55, 0.8) if frosted else rng.uniform(0.2, 0.45)})
    if material == "ceramic":
        c = _jitter(rng, (0.94, 0.93, 0.9), 0.03) if r < 0.5 else _any_colour(rng, (0.15, 0.8), (0.4, 0.95))
        return L("smooth", c, spec=rng.uniform(0.6, 1.0), shininess=rng.uniform(80, 180), reflect=0.25,
                 params={"noise": 0.015})
    if material == "stone":
        if r < 0.5:  # marble
            c = _jitter(rng, (0.9, 0.89, 0.86) if rng.random() < 0.6 else (0.3, 0.3, 0.32), 0.03)
            return L("marble", c, spec=0.5, shininess=70, reflect=0.15,
                     params={"vein": _jitter(rng, 1 - c, 0.1) * 0.6 + c * 0.4, "scale": rng.uniform(0.03, 0.08)})
        c = _jitter(rng, [(0.55, 0.53, 0.5), (0.65, 0.5, 0.45), (0.25, 0.26, 0.28)][int(rng.integers(0, 3))], 0.03)
        return L("granite", c, spec=rng.uniform(0.05, 0.4), shininess=40, params={"size": rng.uniform(0.001, 0.003)})
    if material == "paper":
        c = _jitter(rng, (0.72, 0.57, 0.4), 0.04) if r < 0.55 else (
            _jitter(rng, (0.93, 0.92, 0.88), 0.03) if r < 0.85 else _any_colour(rng, (0.2, 0.6), (0.6, 0.9)))
        return L("fibre", c, spec=0.02, shininess=4, params={"noise": 0.06})
    # A material outside the bundled vocabulary (user table): plain matte grey.
    return L("smooth", _jitter(rng, (0.6, 0.6, 0.6), 0.1), spec=0.1, params={"noise": 0.02})


def albedo(look: Look, p: np.ndarray) -> np.ndarray:
    """Albedo (N, 3) at points ``p`` (N, 3) in the part's texture frame (m; x = grain axis)."""
    fam, pr, s = look.family, look.params, look.seed
    base = look.base[None, :]
    n = len(p)
    if fam == "wood":
        ring = look.period(pr["ring"])
        warp = fbm(p / np.array([20 * ring, 3 * ring, 3 * ring]), s, 3)
        # Distance from a grain axis outside the part gives the familiar arcs.
        rad = np.hypot(p[:, 1] + 7.3 * ring, p[:, 2] + 11.1 * ring) + 2.0 * ring * warp
        rings = (0.5 + 0.5 * np.sin(2 * np.pi * rad / ring)) ** 3
        fibre = value_noise(p / np.array([look.period(0.03), look.period(0.0006), look.period(0.0006)]), s + 7)
        shade = (1 - pr["contrast"] * rings) * (0.93 + 0.14 * fibre)
        return base * shade[:, None]
    if fam == "brushed":
        streak = value_noise(p / np.array([look.period(0.05), look.period(0.0003, 1.5), look.period(0.0003, 1.5)]), s)
        blot = fbm(p / look.period(0.05), s + 3, 2)
        return base * (1 - pr["streak"] / 2 + pr["streak"] * streak + 0.06 * (blot - 0.5))[:, None]
    if fam == "smooth":
        return base * (1 + pr["noise"] * (fbm(p / look.period(0.02), s, 2) - 0.5) * 2)[:, None]
    if fam == "speckle":
        sp = value_noise(p / look.period(pr["size"], 1.5), s)
        return base * (1 + pr["noise"] * (sp - 0.5) * 2)[:, None]
    if fam == "pores":
        v = value_noise(p / look.period(pr["size"], 1.5), s)
        pores = np.clip((0.32 - v) / 0.12, 0, 1)
        return base * (1 - 0.45 * pores + 0.05 * (fbm(p / look.period(0.02), s + 1, 2) - 0.5))[:, None]
    if fam == "weave":
        w = 2 * np.pi / look.period(pr["period"], 3.0)
        sx, sy, sz = np.sin(w * p[:, 0]), np.sin(w * p[:, 1]), np.sin(w * p[:, 2])
        weave = (sx * sy + sy * sz + sz * sx) / 3
        mottle = fbm(p / look.period(0.03), s, 2)
        return base * (0.9 + 0.12 * weave + 0.1 * (mottle - 0.5))[:, None]
    if fam == "grain":
        g = fbm(p / look.period(pr["size"]), s, 3)
        crease = np.clip(1 - np.abs(g - 0.5) / 0.06, 0, 1)
        return base * (1 - 0.3 * crease + 0.08 * (g - 0.5))[:, None]
    if fam == "marble":
        sc = pr["scale"]
        turb = fbm(p / look.period(sc), s, 4)
        v = np.sin((p[:, 0] + 0.6 * p[:, 1] + 0.3 * p[:, 2]) * 2 * np.pi / look.period(3 * sc) + 9 * turb)
        vein = (1 - np.abs(v)) ** 10
        return base * (1 - vein[:, None]) + pr["vein"][None, :] * vein[:, None]
    if fam == "granite":
        g = value_noise(p / look.period(pr["size"], 1.5), s)
        g2 = value_noise(p / look.period(pr["size"] * 1.7, 1.5), s + 5)
        dark = (g < 0.25)[:, None] * 0.45
        light = (g2 > 0.8)[:, None] * 0.35
        return np.clip(base * (1 - dark) + light * (1 - base), 0, 1)
    if fam == "fibre":
        f = value_noise(p / look.period(0.0005, 1.5), s)
        blot = fbm(p / look.period(0.04), s + 2, 2)
        return base * (1 + pr["noise"] * (f - 0.5) + 0.05 * (blot - 0.5))[:, None]
    if fam == "glass":
        return np.repeat(base, n, axis=0)
    raise ValueError(f"unknown texture family {fam}")


def _env(r: np.ndarray) -> np.ndarray:
    """A studio environment seen along reflected rays ``r``: bright above, dark below."""
    z = r[:, 2]
    return 0.25 + 0.7 * np.clip((z + 0.15) / 0.6, 0, 1) + 0.25 * np.clip(1 - np.abs(z - 0.55) / 0.1, 0, 1)


def shade(look: Look, alb: np.ndarray, n: np.ndarray, view: np.ndarray, light: np.ndarray,
          behind: np.ndarray) -> np.ndarray:
    """Shaded colour (N, 3).

    ``n`` surface normals facing the camera, ``view`` unit vectors from the surface to the
    camera, ``light`` unit direction to the key light (world), ``behind`` the background
    colour behind each pixel (glass lets it through).
    """
    ndl = np.clip(n @ light, 0, None)
    ndv = np.clip(np.sum(n * view, axis=1), 0, 1)
    # Sky from above, floor bounce below, and a weak fill from the camera so that views
    # facing away from the key light still show their texture.
    ambient = 0.28 + 0.12 * n[:, 2] + 0.16 * ndv
    diffuse = alb * (ambient + 0.6 * ndl)[:, None]
    h = light[None, :] + view
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    spec = look.spec * np.clip(np.sum(n * h, axis=1), 0, None) ** look.shininess * (ndl > 0)
    r = 2 * ndv[:, None] * n - view  # mirror direction of the view ray
    env = _env(r)[:, None]
    fres = (0.04 + 0.96 * (1 - ndv) ** 5)[:, None]
    if look.family == "glass":
        op = look.params["opacity"]
        trans = behind * alb * (0.85 + 0.15 * ndv[:, None])
        body = alb * (ambient + 0.5 * ndl)[:, None] * 0.8
        col = (1 - op) * trans + op * body
        col = col * (1 - fres) + fres * env * 0.9 + look.reflect * 0.15 * env
        return col + spec[:, None]
    metal = look.metal
    col = (1 - metal) * diffuse + metal * alb * (0.15 + 0.8 * env + 0.3 * ndl[:, None])
    col = col + look.reflect * fres * env
    spec_col = (1 - metal) + metal * alb
    return col + spec[:, None] * spec_col


# ----------------------------------------------------------------------------- backgrounds
def background(rng: np.random.Generator, kind: str, size: int, tone: np.ndarray) -> np.ndarray:
    """A light product-shot backdrop (size, size, 3) in [0, 1].

    ``plain``: near-uniform ``tone``; ``gradient``: a vertical fall-off and vignette;
    ``clutter``: a gradient with soft pale shapes (harder for mask-free foreground).
    """
    if kind == "plain":
        return np.broadcast_to(tone, (size, size, 3)).copy()
    y, x = np.mgrid[0:size, 0:size] / max(size - 1, 1)
    fall = rng.uniform(0.05, 0.12)
    vign = 1 - 0.06 * ((x - 0.5) ** 2 + (y - 0.45) ** 2) * 4
    img = tone[None, None, :] * ((1 - fall * y) * vign)[..., None]
    if kind == "clutter":
        for _ in range(int(rng.integers(4, 10))):
            cx, cy = rng.uniform(-0.1, 1.1, 2)
            ax, ay = rng.uniform(0.05, 0.3, 2)
            col = _any_colour(rng, (0.05, 0.35), (0.6, 0.95))
            ellipse, sharp, strength = rng.random() < 0.5, rng.uniform(4, 12), rng.uniform(0.5, 0.9)
            # Only the shape's bounding box is touched (its weight is 0 outside).
            c0, c1 = max(int((cx - ax) * (size - 1)), 0), min(int((cx + ax) * (size - 1)) + 2, size)
            r0, r1 = max(int((cy - ay) * (size - 1)), 0), min(int((cy + ay) * (size - 1)) + 2, size)
            if c0 >= c1 or r0 >= r1:
                continue
            xs, ys = x[r0:r1, c0:c1], y[r0:r1, c0:c1]
            if ellipse:
                m = 1 - ((xs - cx) / ax) ** 2 - ((ys - cy) / ay) ** 2
            else:
                m = 1 - np.maximum(np.abs(xs - cx) / ax, np.abs(ys - cy) / ay)
            m = np.clip(m * sharp, 0, 1)[..., None] * strength
            img[r0:r1, c0:c1] = img[r0:r1, c0:c1] * (1 - m) + col[None, None, :] * m
    return img
