"""Configuration of the built-in synthetic scene (``dpges synth OUT_DIR``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal


class SynthError(ValueError):
    """Bad synth configuration, an unusable output folder, or no headless OpenGL."""


@dataclass
class SynthConfig:
    """Render the built-in procedural scene (textured objects, thin wires and leaves, a glossy
    part, occlusions) with OpenGL to a NeRF-Synthetic folder, plus an initial point cloud."""

    out_dir: Path
    """Folder to write the scene to (created if missing)."""
    width: int = 128
    """Image width in pixels."""
    height: int = 128
    """Image height in pixels."""
    num_train: int = 40
    """Number of training views (a Fibonacci spiral on the upper hemisphere)."""
    num_test: int = 10
    """Number of test views (placed in the gaps between the training views; also the val split)."""
    seed: int = 0
    """Seed of everything random: object layout, colours, light, camera spiral phase, point samples."""
    depth_normals: bool = False
    """Also write per-view depth maps (r_i_depth.npy, view-space z) and world normals (r_i_normal.npy)."""
    num_points: int = 20000
    """Number of points in the initial cloud points3d.ply (sampled on the surfaces)."""
    point_noise: float = 0.01
    """Standard deviation of the Gaussian noise added to the cloud's positions, in scene units."""
    background: Literal["transparent", "white", "black"] = "transparent"
    """Empty pixels: transparent (alpha 0, like NeRF-Synthetic), or composited on white/black with alpha 1."""
    camera_angle_x: float = 0.6911112070083618
    """Horizontal field of view in radians (NeRF-Synthetic's value by default)."""
    radius: float = 4.0
    """Distance of the cameras from the scene centre (objects lie inside [-1.3, 1.3]^3)."""
    samples: int = 4
    """Antialiasing: render at samples x the size and box-filter down (samples^2 rays per pixel)."""
    overwrite: bool = False
    """Write into OUT_DIR even if it holds files that dpges synth did not write."""

    def validate(self) -> None:
        """Raise :class:`SynthError` naming the bad field and a valid range."""

        def bad(name: str, why: str) -> SynthError:
            return SynthError(f"synth: --{name.replace('_', '-')} {why} (got {getattr(self, name)!r})")

        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 8 <= v <= 4096:
                raise bad(name, "must be an integer in [8, 4096]")
        for name, lo in (("num_train", 1), ("num_test", 0), ("num_points", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise bad(name, f"must be an integer >= {lo}")
        if self.num_train > 10000 or self.num_test > 10000:
            raise SynthError("synth: at most 10000 train and 10000 test views")
        if self.num_points > 50_000_000:
            raise bad("num_points", "must be <= 50,000,000")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise bad("seed", "must be a non-negative integer")
        if not isinstance(self.samples, int) or isinstance(self.samples, bool) or not 1 <= self.samples <= 8:
            raise bad("samples", "must be an integer in [1, 8]")
        if not (math.isfinite(self.point_noise) and 0.0 <= self.point_noise <= 1.0):
            raise bad("point_noise", "must be a finite number in [0, 1]")
        if not (math.isfinite(self.camera_angle_x) and 0.05 < self.camera_angle_x < 3.0):
            raise bad("camera_angle_x", "must be a field of view in radians in (0.05, 3.0)")
        # The camera must stay outside the scene's bounding sphere (radius ~1.3*sqrt(3)).
        if not (math.isfinite(self.radius) and 2.5 <= self.radius <= 100.0):
            raise bad("radius", "must be in [2.5, 100] (the cameras must be outside the objects)")
        if self.background not in ("transparent", "white", "black"):
            raise bad("background", "must be one of transparent, white, black")
        self.out_dir = Path(self.out_dir)
