"""Pinhole cameras in OpenCV axes (x right, y down, z forward), world z up, metres."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Camera:
    K: np.ndarray  # (3, 3) intrinsics in pixels
    c2w: np.ndarray  # (4, 4) camera-to-world, translation in metres
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        return self.c2w[:3, 3]

    def to_json(self) -> dict:
        return {"K": [[float(v) for v in row] for row in self.K],
                "c2w": [[float(v) for v in row] for row in self.c2w],
                "width": self.width, "height": self.height}


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world (4, 4) for a camera at ``eye`` looking at ``target`` (OpenCV axes)."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, float))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)  # x cross y = z keeps the frame right-handed
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


def sample_cameras(rng: np.random.Generator, target: np.ndarray, radius: float,
                   views: int, size: int) -> list[Camera]:
    """``views`` cameras on a ring around ``target`` that all frame a sphere of ``radius`` (m).

    Azimuths are evenly spaced with jitter (so every side is seen), elevations 8-45 degrees,
    one focal length per object (field of view 30-50 degrees) and a distance that leaves a
    margin of 8-25 % around the bounding sphere.
    """
    fov = math.radians(rng.uniform(30, 50))
    f = (size / 2) / math.tan(fov / 2)
    c = (size - 1) / 2  # pixel centres sit at integer coordinates
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    az0 = rng.uniform(0, 2 * math.pi)
    cams = []
    for i in range(views):
        az = az0 + 2 * math.pi * i / views + rng.uniform(-0.25, 0.25) * 2 * math.pi / views
        el = math.radians(rng.uniform(8, 45))
        dist = radius * rng.uniform(1.08, 1.25) / math.sin(fov / 2)
        eye = target + dist * np.array([math.cos(el) * math.cos(az),
                                        math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(Camera(K.copy(), look_at(eye, target), size, size))
    return cams


def pixel_rays(cam: Camera) -> np.ndarray:
    """World ray directions (H*W, 3), row-major, scaled so each has camera z = 1."""
    K, R = cam.K, cam.c2w[:3, :3]
    x = (np.arange(cam.width, dtype=np.float64) - K[0, 2]) / K[0, 0]
    y = (np.arange(cam.height, dtype=np.float64) - K[1, 2]) / K[1, 1]
    # d = x * right + y * down + forward, built by broadcasting (no per-pixel matmul).
    d = x[None, :, None] * R[:, 0] + y[:, None, None] * R[:, 1] + R[:, 2]
    return d.reshape(-1, 3)


def project(cam: Camera, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates u, v and depth z (m) of world points ``p`` (N, 3)."""
    w2c = np.linalg.inv(cam.c2w)
    pc = p @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.K[0, 0] * pc[:, 0] / z + cam.K[0, 2]
        v = cam.K[1, 1] * pc[:, 1] / z + cam.K[1, 2]
    return u, v, z
