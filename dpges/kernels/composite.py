"""Final DP-GES composite, and the one-call renderer used by training and tests.

``composite`` implements C = (C_s + C_G) / (W_s + W_G) with W_s = 1 (METHOD.md §4.3).
``render_dpges`` chains projection -> colour -> surfel peel -> Gaussian splat -> composite for
one camera and returns every intermediate result.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from .constants import CUTOFF, FRUSTUM_CLAMP, MIP_FILTER, NEAR, NUM_LAYERS, RIM_WEIGHT
from .colour import colour_at
from .peel import PeelOutput, surfel_peel
from .projection import (
    GaussianProjection,
    SurfelProjection,
    camera_position,
    project_gaussians,
    project_surfels,
)
from .splat import SplatOutput, gaussian_splat
from .validate import KernelInputError, check_tensor

__all__ = ["composite", "SurfelParams", "GaussianParams", "RenderOptions", "RenderOutput", "render_dpges"]


def composite(c_s: Tensor, c_g: Tensor, w_g: Tensor) -> Tensor:
    """C = (C_s + C_G) / (1 + W_G).

    Args:
        c_s: (H,W,3) surfel composite (unit weight, METHOD.md §4.2).
        c_g: (H,W,3) Gaussian colour sum.  w_g: (H,W) Gaussian weight sum (>= 0).
    Returns:
        (H,W,3).
    """
    check_tensor("c_s", c_s, (None, None, 3))
    check_tensor("c_g", c_g, tuple(c_s.shape))
    check_tensor("w_g", w_g, tuple(c_s.shape[:2]))
    return (c_s + c_g) / (1.0 + w_g)[..., None]


@dataclass
class SurfelParams:
    """Activated surfel tensors for one render (N surfels)."""

    means: Tensor
    """(N,3) centres."""
    quats: Tensor
    """(N,4) raw quaternions (w,x,y,z)."""
    scales: Tensor
    """(N,2) activated scales."""
    sh: Tensor
    """(N,C,3) SH coefficients (the SH part of SB when ``sb`` is set)."""
    eps: Tensor
    """(N,) depth margins epsilon (METHOD.md §6); no grad is used."""
    sb: Tensor | None = None
    """(N,L,6) spherical-beta lobes, or None for the SH colour model."""


@dataclass
class GaussianParams:
    """Activated Gaussian tensors for one render (M Gaussians)."""

    means: Tensor
    """(M,3) centres."""
    quats: Tensor
    """(M,4) raw quaternions (w,x,y,z)."""
    scales: Tensor
    """(M,3) activated scales."""
    opacities: Tensor
    """(M,) activated peak opacity."""
    sh: Tensor
    """(M,C,3) SH coefficients."""
    sb: Tensor | None = None
    """(M,L,6) spherical-beta lobes, or None."""


@dataclass
class RenderOptions:
    """Switches of the DP-GES renderer (defaults: the paper's model)."""

    num_layers: int = NUM_LAYERS
    """Number of peeled surfel layers K (1..4)."""
    w: float = RIM_WEIGHT
    """Surfel opacity modulation: A = min(1, w G)."""
    near: float = NEAR
    """Near plane (view z) for surfels and Gaussians."""
    surfel_cutoff: float = CUTOFF
    """Local radius of the surfel screen box."""
    gaussian_cutoff: float = CUTOFF
    """Gaussian screen radius in standard deviations."""
    mip: float | None = MIP_FILTER
    """2D filter variance of the Gaussian footprint; None disables it."""
    clamp: float = FRUSTUM_CLAMP
    """Frustum clamp factor of the EWA Jacobian."""
    sh_degree: int | None = None
    """Active SH degree (None: the full degree stored in ``sh``)."""
    trans_grad: bool = True
    """Propagate Gaussian-pass gradients into the surfel transmittance (off = ablation)."""
    return_maps: bool = False
    """Also return the surfel depth and normal maps."""
    return_score: bool = False
    """Also return the per-Gaussian contribution score."""
    backend: str = "auto"
    """Kernel backend for projection, colour, peel and splat: auto, cpp or torch."""


@dataclass
class RenderOutput:
    """Everything ``render_dpges`` computed."""

    color: Tensor
    """(H,W,3) final colour C."""
    peel: PeelOutput
    """Surfel peel outputs (C_s, T, A, ids, depths, ...)."""
    splat: SplatOutput
    """Gaussian pass outputs (C_G, W_G, score)."""
    surfel_proj: SurfelProjection
    """Surfel projection."""
    gaussian_proj: GaussianProjection
    """Gaussian projection."""
    surfel_colours: Tensor
    """(N,3) surfel colours for this view."""
    gaussian_colours: Tensor
    """(M,3) Gaussian colours for this view."""
    extras: dict = field(default_factory=dict)
    """Room for callers; unused here."""


def _degree(sh: Tensor, sh_degree: int | None) -> int:
    if sh_degree is not None:
        return sh_degree
    d = int(round(sh.shape[1] ** 0.5)) - 1
    if (d + 1) ** 2 != sh.shape[1]:
        raise KernelInputError(f"sh has {sh.shape[1]} coefficients; pass sh_degree explicitly")
    return d


def _colours(sh: Tensor, sb: Tensor | None, means: Tensor, campos: Tensor, sh_degree: int | None,
             backend: str) -> Tensor:
    # clamp at 0: METHOD.md §12-A17
    return colour_at(means, campos, sh, None, _degree(sh, sh_degree), sb=sb, clamp=True, backend=backend)


def render_dpges(
    surfels: SurfelParams,
    gaussians: GaussianParams,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    background: Tensor,
    options: RenderOptions | None = None,
) -> RenderOutput:
    """Render one view with the DP-GES model (METHOD.md §4).

    Args:
        surfels, gaussians: activated parameters.
        viewmat: (4,4) world->camera.  K: (3,3).  width, height: image size.
        background: (3,) background colour C_b.
        options: :class:`RenderOptions`.
    Returns:
        :class:`RenderOutput`; ``color`` = (C_s + C_G) / (1 + W_G).
    """
    o = options or RenderOptions()
    campos = camera_position(viewmat)
    sp = project_surfels(
        surfels.means, surfels.quats, surfels.scales, viewmat, K, width, height, near=o.near, cutoff=o.surfel_cutoff,
        backend=o.backend,
    )
    s_col = _colours(surfels.sh, surfels.sb, surfels.means, campos, o.sh_degree, o.backend)
    peel = surfel_peel(
        sp.transmats,
        s_col,
        surfels.eps,
        sp.means2d,
        sp.radii,
        sp.valid,
        width,
        height,
        background=background,
        num_layers=o.num_layers,
        w=o.w,
        near=o.near,
        normals=sp.normals if o.return_maps else None,
        return_maps=o.return_maps,
        backend=o.backend,
    )
    gp = project_gaussians(
        gaussians.means,
        gaussians.quats,
        gaussians.scales,
        gaussians.opacities,
        viewmat,
        K,
        width,
        height,
        near=o.near,
        mip=o.mip,
        cutoff=o.gaussian_cutoff,
        clamp=o.clamp,
        backend=o.backend,
    )
    g_col = _colours(gaussians.sh, gaussians.sb, gaussians.means, campos, o.sh_degree, o.backend)
    splat = gaussian_splat(
        gp.means2d,
        gp.conics,
        gp.opacities,
        g_col,
        gp.depths,
        gp.radii,
        gp.valid,
        peel.trans,
        peel.depths_adj,
        peel.d_cull,
        trans_grad=o.trans_grad,
        return_score=o.return_score,
        backend=o.backend,
    )
    color = composite(peel.color, splat.color, splat.weight)
    return RenderOutput(
        color=color,
        peel=peel,
        splat=splat,
        surfel_proj=sp,
        gaussian_proj=gp,
        surfel_colours=s_col,
        gaussian_colours=g_col,
    )

