"""Camera placement of the synthetic scene: train views on a hemisphere spiral, test views in its gaps."""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
Z_MIN, Z_MAX = 0.12, 0.94
"""Range of the unit view direction's z (elevation ~7 to ~70 degrees): the upper hemisphere
without the grazing ring (ground seen edge-on) and the pole (look-at with +z up degenerates)."""


def fibonacci_band(n: int, phase: float, z_min: float = Z_MIN, z_max: float = Z_MAX) -> np.ndarray:
    """(n, 3) unit directions of a Fibonacci spiral, area-uniform on the band ``z in [z_min, z_max]``.

    ``z_k = z_min + (z_max - z_min) (k + 1/2) / n``, ``phi_k = k * golden_angle + phase``.
    """
    k = np.arange(n, dtype=np.float64)
    z = z_min + (z_max - z_min) * (k + 0.5) / max(n, 1)
    phi = k * GOLDEN_ANGLE + phase
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def gap_directions(train: np.ndarray, m: int, phase: float) -> np.ndarray:
    """(m, 3) directions in the gaps of ``train``: greedy farthest-point picks (from the train
    set and from each other) among a dense spiral, kept off the band's edges so that test views
    lie between training views rather than beyond them."""
    if m == 0:
        return np.zeros((0, 3))
    margin = 0.15 * (Z_MAX - Z_MIN)
    cand = fibonacci_band(64 * m + 256, phase, Z_MIN + margin, Z_MAX - margin)
    chosen: list[np.ndarray] = []
    # cosine of the angle to the nearest already-taken direction; smaller = farther
    nearest = (cand @ train.T).max(1)
    for _ in range(m):
        i = int(np.argmin(nearest))
        chosen.append(cand[i])
        nearest = np.maximum(nearest, cand @ cand[i])
    return np.array(chosen)


def make_cameras(dirs: np.ndarray, radius: float, width: int, height: int, camera_angle_x: float,
                 prefix: str) -> list[Camera]:
    """Cameras at ``radius * dir`` looking at the origin, +z up in the image, NeRF-Synthetic
    intrinsics ``fx = fy = W / (2 tan(camera_angle_x / 2))``, principal point ``(W/2, H/2)``."""
    f = 0.5 * width / math.tan(0.5 * camera_angle_x)
    cams = []
    for i, d in enumerate(dirs):
        cams.append(Camera.look_at(radius * d, np.zeros(3), np.array([0.0, 0.0, 1.0]), fx=f, fy=f,
                                   cx=0.5 * width, cy=0.5 * height, width=width, height=height,
                                   near=0.05 * radius, far=4.0 * radius, image_name=f"{prefix}/r_{i}"))
    return cams
