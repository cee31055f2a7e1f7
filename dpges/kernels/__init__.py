"""dpges.kernels — the rasterizers (layer 1: depends on torch only).

Every op has a readable PyTorch reference (device-agnostic; the specification and the test
oracle) and a compiled C++17/OpenMP kernel with a hand-written backward, behind one function
with ``backend="auto"|"cpp"|"torch"`` (see ``_build.resolve_backend``).

| op | module | formula lives in |
|---|---|---|
| surfel ray-splat transforms, Gaussian EWA projection | ``projection`` (+ ``csrc/projection_math.h``) | METHOD.md §2.1, §2.2 |
| SH / spherical-beta colour | ``colour`` | METHOD.md §2.3 |
| DP-GES surfel peel (k-buffer, T_k, C_s, D~, d_cull) | ``peel`` (+ ``csrc/peel_math.h``) | METHOD.md §4.1-4.3, §5 |
| transmittance-modulated sort-free Gaussian splat | ``splat`` (+ ``csrc/splat_math.h``) | METHOD.md §4.3, §5 |
| composite C = (C_s + C_G)/(1 + W_G), full render | ``composite`` | METHOD.md §4.3 |
| sorted 2DGS rasterizer (stage A) | ``raster2dgs`` | METHOD.md §8.1 |
| sorted 3DGS rasterizer (stage B) | ``raster3dgs`` | METHOD.md §8.2 |
| SSIM (loss and metric) | ``ssim`` | METHOD.md §7 |

Names are imported lazily so ``import dpges.kernels`` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "project_surfels": "projection", "project_gaussians": "projection",
    "SurfelProjection": "projection", "GaussianProjection": "projection",
    "eval_sh": "colour", "sh_colour": "colour", "sb_colour": "colour", "view_dirs": "colour",
    "surfel_peel": "peel", "PeelOutput": "peel",
    "gaussian_splat": "splat", "SplatOutput": "splat",
    "composite": "composite", "render_dpges": "composite", "SurfelParams": "composite",
    "GaussianParams": "composite", "RenderOptions": "composite", "RenderOutput": "composite",
    "KernelInputError": "validate",
    "rasterize_2dgs": "raster2dgs", "Raster2DGSOutput": "raster2dgs",
    "rasterize_3dgs": "raster3dgs", "Raster3DGSOutput": "raster3dgs",
    "depth_to_normal": "geometry", "depth_to_points": "geometry",
    "ssim": "ssim",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        mod = importlib.import_module(f".{_EXPORTS[name]}", __name__)
        return getattr(mod, name)
    raise AttributeError(f"module 'dpges.kernels' has no attribute {name!r}")
