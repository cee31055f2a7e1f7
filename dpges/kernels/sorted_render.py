"""One-call renderers of the sorted-splatting baselines (METHOD.md §8.4): 3DGS and 2DGS.

They draw the models of the ``3dgs`` and ``2dgs`` training modes the way those modes trained
them (the projection, colour and rasterizer calls of stage B and stage A, unchanged), so that
``dpges eval`` / ``render`` score and show a baseline with its own renderer:

* :func:`render_3dgs` — EWA projection with the 0.1 px² Mip filter, SH or spherical-beta colour,
  front-to-back sorted compositing α = min(0.99, σ G) (:func:`rasterize_3dgs`);
* :func:`render_2dgs` — ray-splat projection of the first two scales, SH colour, sorted 2DGS
  compositing (:func:`rasterize_2dgs`).

Both return ``(color (H,W,3), depth (H,W), alpha (H,W))``; depth is the expected view depth
(Σ w d / Σ w, 0 where nothing was hit) for 3DGS and the median depth for 2DGS.
"""

from __future__ import annotations

from torch import Tensor

from .colour import colour_at
from .composite import GaussianParams
from .constants import MIP_FILTER
from .projection import camera_position, project_gaussians, project_surfels
from .raster2dgs import CUTOFF, NEAR, rasterize_2dgs
from .raster3dgs import rasterize_3dgs

__all__ = ["render_3dgs", "render_2dgs"]


def _sh_degree(g: GaussianParams) -> int:
    return int(round(g.sh.shape[1] ** 0.5)) - 1


def _colours(g: GaussianParams, campos: Tensor, backend: str) -> Tensor:
    sb = g.sb if g.sb is not None and g.sb.shape[1] > 0 else None
    return colour_at(g.means, campos, g.sh, None, _sh_degree(g), sb=sb, backend=backend)


def render_3dgs(g: GaussianParams, viewmat: Tensor, K: Tensor, width: int, height: int, background: Tensor, *,
                mip: float = MIP_FILTER, backend: str = "auto") -> tuple[Tensor, Tensor, Tensor]:
    """Sorted 3DGS render of activated Gaussians ``g`` (M) into one camera.

    Args:
        viewmat: (4,4) world-to-camera.  K: (3,3) intrinsics.  background: (3,) linear RGB.
    Returns:
        color (H,W,3) = Σ_i c_i α_i Π_{j<i}(1 − α_j) + T C_b, depth (H,W) expected, alpha (H,W).
    """
    proj = project_gaussians(g.means, g.quats, g.scales, g.opacities, viewmat, K, width, height, mip=mip,
                             backend=backend)
    colours = _colours(g, camera_position(viewmat), backend)
    out = rasterize_3dgs(proj.means2d, proj.conics, proj.opacities, colours, proj.depths, proj.radii, proj.valid,
                         width, height, background=background, backend=backend)
    return out.color, out.depth_expected, out.alpha


def render_2dgs(g: GaussianParams, viewmat: Tensor, K: Tensor, width: int, height: int, background: Tensor, *,
                backend: str = "auto") -> tuple[Tensor, Tensor, Tensor]:
    """Sorted 2DGS render of splats stored as flat Gaussians ``g`` (the first two scales span
    the splat; the third is ignored).

    Returns:
        color (H,W,3), depth (H,W) of the median fragment (0 if none), alpha (H,W).
    """
    proj = project_surfels(g.means, g.quats, g.scales[:, :2], viewmat, K, width, height, near=NEAR, cutoff=CUTOFF,
                           backend=backend)
    colours = _colours(g, camera_position(viewmat), backend)
    out = rasterize_2dgs(proj.transmats, colours, g.opacities, proj.depths, proj.means2d, proj.radii, proj.normals,
                         proj.valid, width, height, background=background, backend=backend)
    return out.color, out.depth_median, out.alpha


def render_sorted(kind: str, g: GaussianParams, viewmat: Tensor, K: Tensor, width: int, height: int,
                  background: Tensor, backend: str = "auto") -> tuple[Tensor, Tensor, Tensor]:
    """:func:`render_3dgs` (``kind`` "3dgs") or :func:`render_2dgs` ("2dgs")."""
    if kind == "3dgs":
        return render_3dgs(g, viewmat, K, width, height, background, backend=backend)
    if kind == "2dgs":
        return render_2dgs(g, viewmat, K, width, height, background, backend=backend)
    raise ValueError(f"render_sorted: unknown kind {kind!r} (3dgs or 2dgs)")
