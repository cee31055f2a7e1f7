"""Sorted 3DGS rasterizer with a Gaussian kernel (stage B, METHOD.md §8.2).

Stage B trains Gaussians with DBS-MCMC whose Beta kernel is replaced by the Gaussian kernel, so
it needs a plain 3DGS front-to-back rasterizer.  The caller projects with
:func:`dpges.kernels.projection.project_gaussians` and evaluates the colours itself; this op
composites.  Two implementations, one contract: a PyTorch reference
(:func:`rasterize_3dgs_torch`, autograd does the backward; device-agnostic) and a C++17/OpenMP
kernel with a hand-written backward (``csrc/raster3dgs.cpp``, maths in
``csrc/raster3dgs_math.h``).  :func:`rasterize_3dgs` (``backend="auto"``) picks one.

Model, per pixel centre x = (i + 0.5, j + 0.5) and Gaussian g (d = x - means2d_g, conic (a, b, c)):

* g is a candidate iff ``valid[g]``, ``radii[g] > 0`` and |dx| <= r_g and |dy| <= r_g (the square
  box; defined per pixel, so the result does not depend on the tiling).
* power = -0.5 (a dx^2 + 2 b dx dy + c dy^2); alpha = min(0.99, o_g exp(power)); skip if
  power > 0 or alpha < 1/255.
* Candidates in increasing (depths[g], g) order (view depth of the centre, ties by index).
* T_1 = 1; T_next = T (1 - alpha); if T_next < 1e-4 the pixel stops and g is *not* blended (3DGS
  early termination); otherwise w = alpha T and T <- T_next.

Outputs (sums over the blended Gaussians i of a pixel):

* color = sum w_i c_i + T_final C_b;  alpha = 1 - T_final (= sum w_i).
* depth_sum = sum w_i d_i;  depth_expected = depth_sum / alpha (0 where alpha = 0).
* per Gaussian ``max_weight`` (max over pixels of w) and ``n_pixels`` (pixels where it was
  blended), no grad: visibility / pruning signals for MCMC and densification.

Gradients flow to means2d, conics, opacities, colours, depths (through depth_sum) and background;
radii and valid are discrete.  The 0.99 clamp blocks the gradient where o exp(power) > 0.99 (the
exact derivative of the clamped model, as torch.clamp).

The compiled kernel bins Gaussians into 16x16 tiles (lists sorted once by (depth, index)), runs
OpenMP over tiles, and back-propagates per pixel back to front from the saved T_final and last
contributor (T_k = T_{k+1} / (1 - alpha_k), as 3DGS).  Every (tile, Gaussian) pair owns one
gradient slot that is summed in a fixed order, so its gradients are bitwise deterministic for
any thread count.

Densification statistic.  ``means2d`` is an input, so autograd delivers dL/dmeans2d (call
``means2d.retain_grad()`` on the projected means, or project from a leaf).  Its unit is
**pixels**: dL/d(pixel position).  3DGS's ``viewspace_points`` gradient is w.r.t. NDC
coordinates, pixel = ((ndc + 1) W - 1) / 2, so dL/dndc = dL/dpixel * (W/2, H/2);
:func:`means2d_grad_to_ndc` converts, and 3DGS's threshold 2e-4 applies to the norm of the
result (accumulated over views where ``n_pixels > 0``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ._build import EXTENSIONS, resolve_backend
from .validate import KernelInputError, check_count, check_image_size, check_same, check_tensor

__all__ = [
    "Raster3DGSOutput",
    "rasterize_3dgs",
    "rasterize_3dgs_torch",
    "means2d_grad_to_ndc",
    "candidate_pairs",
    "benchmark_case",
    "MIN_ALPHA",
    "MAX_ALPHA",
    "MIN_TRANS",
]

MIN_ALPHA = 1.0 / 255.0
"""Skip a Gaussian at a pixel where its alpha is below this (3DGS)."""
MAX_ALPHA = 0.99
"""3DGS alpha clamp."""
MIN_TRANS = 1e-4
"""3DGS early termination: stop before blending when T_next would fall below this."""

_EXT = ("dpges_raster3dgs", EXTENSIONS["dpges_raster3dgs"])


@dataclass
class Raster3DGSOutput:
    """Result of :func:`rasterize_3dgs` (H x W image, M Gaussians)."""

    color: Tensor
    """(H,W,3) sum w c + T_final C_b  [differentiable]."""
    alpha: Tensor
    """(H,W) 1 - T_final  [differentiable]."""
    depth_sum: Tensor
    """(H,W) sum w d, d = view depth of the centre  [differentiable]."""
    depth_expected: Tensor
    """(H,W) depth_sum / alpha, 0 where alpha == 0  [differentiable]."""
    max_weight: Tensor
    """(M,) max over pixels of the blending weight w (0 if never blended); no grad."""
    n_pixels: Tensor
    """(M,) int32 number of pixels where the Gaussian was blended; no grad."""


def means2d_grad_to_ndc(grad_means2d: Tensor, width: int, height: int) -> Tensor:
    """Convert dL/dmeans2d from pixels to 3DGS's NDC units (its ``viewspace_points.grad``).

    pixel = ((ndc + 1) W - 1) / 2  =>  dL/dndc = dL/dpixel * (W/2, H/2).

    Args:
        grad_means2d: (M,2) gradient w.r.t. the pixel-space means.
        width, height: image size.
    Returns:
        (M,2) gradient in NDC units (3DGS's densification threshold 2e-4 applies to its norm).
    """
    return grad_means2d * grad_means2d.new_tensor([0.5 * width, 0.5 * height])


# ---------------------------------------------------------------------------------------------
# PyTorch reference
# ---------------------------------------------------------------------------------------------


def candidate_pairs(means2d: Tensor, opacities: Tensor, radii: Tensor, valid: Tensor, width: int, height: int):
    """All (Gaussian, pixel) pairs whose pixel centre lies in the Gaussian's square box.

    Enumerates each box's pixel range with one pixel of slack, then applies the exact test
    |(i + 0.5) - m| <= r in the input precision (the same arithmetic as the compiled kernel).
    Gaussians that can never reach 1/255 (opacity < 1/255) are skipped; this changes nothing.

    Returns:
        (gid, col, row): (P,) int64 Gaussian index and pixel column/row, Gaussian-major.
    """
    dev = means2d.device
    m = means2d.detach()
    r = radii.detach()
    drawable = valid & (r > 0) & (opacities.detach() >= MIN_ALPHA)
    x0 = torch.clamp(torch.floor(m[:, 0] - r - 0.5) - 1, min=0)
    x1 = torch.clamp(torch.ceil(m[:, 0] + r - 0.5) + 1, max=width - 1)
    y0 = torch.clamp(torch.floor(m[:, 1] - r - 0.5) - 1, min=0)
    y1 = torch.clamp(torch.ceil(m[:, 1] + r - 0.5) + 1, max=height - 1)
    nx = torch.where(drawable, x1 - x0 + 1, torch.zeros_like(x0)).clamp(min=0).to(torch.int64)
    ny = torch.where(drawable, y1 - y0 + 1, torch.zeros_like(y0)).clamp(min=0).to(torch.int64)
    cnt = nx * ny
    gid = torch.repeat_interleave(torch.arange(m.shape[0], device=dev), cnt)
    start = torch.cumsum(cnt, 0) - cnt
    k = torch.arange(gid.shape[0], device=dev) - start[gid]
    col = x0.to(torch.int64)[gid] + k % nx[gid]
    row = y0.to(torch.int64)[gid] + torch.div(k, nx[gid], rounding_mode="floor")
    dt = means2d.dtype
    dx = (col.to(dt) + 0.5) - m[gid, 0]
    dy = (row.to(dt) + 0.5) - m[gid, 1]
    inside = (dx.abs() <= r[gid]) & (dy.abs() <= r[gid])
    return gid[inside], col[inside], row[inside]


def _pair_alpha(means2d, conics, opacities, gid, col, row):
    """Differentiable per-pair quantities: (power, v = o exp(power), alpha = min(0.99, v))."""
    dt = means2d.dtype
    dx = (col.to(dt) + 0.5) - means2d[gid, 0]
    dy = (row.to(dt) + 0.5) - means2d[gid, 1]
    q = conics[gid]
    power = -0.5 * (q[:, 0] * dx * dx + 2.0 * q[:, 1] * dx * dy + q[:, 2] * dy * dy)
    v = opacities[gid] * torch.exp(power)
    return power, v, torch.clamp(v, max=MAX_ALPHA)


def rasterize_3dgs_torch(means2d, conics, opacities, colours, depths, radii, valid, width, height):
    """The PyTorch reference on validated inputs (see the module doc for the model).

    Returns the raw tuple (color_fg (H,W,3) = sum w c, depth_sum (H,W), t_final (H,W),
    max_weight (M,), n_pixels (M,) int32); the background is added by :func:`rasterize_3dgs`.

    Front-to-back compositing is done densely per pixel: the contributing pairs of each covered
    pixel, sorted by (depth, index), are laid out in a (pixels, L_max) matrix of (1 - alpha)
    (padded with 1) and multiplied up with ``cumprod``, the same sequence of products the
    compiled kernel makes.  Memory grows with (covered pixels) x (longest pixel list).
    """
    n = means2d.shape[0]
    dev, dt = means2d.device, means2d.dtype
    hw = width * height
    gid, col, row = candidate_pairs(means2d, opacities, radii, valid, width, height)
    power, v, alpha = _pair_alpha(means2d, conics, opacities, gid, col, row)
    ok = (power.detach() <= 0) & (v.detach() >= MIN_ALPHA)
    gid, pix, alpha = gid[ok], (row * width + col)[ok], alpha[ok]

    # Sort by (pixel, depth, index): rank Gaussians by (depth, index), then one int64 key.
    order = torch.sort(depths.detach(), stable=True).indices
    rank = torch.empty_like(order)
    rank[order] = torch.arange(n, device=dev)
    perm = torch.argsort(pix * max(n, 1) + rank[gid])
    gid, pix, alpha = gid[perm], pix[perm], alpha[perm]

    upix, counts = torch.unique_consecutive(pix, return_counts=True)
    nseg = upix.shape[0]
    lmax = int(counts.max()) if nseg > 0 else 1
    seg = torch.repeat_interleave(torch.arange(nseg, device=dev), counts)
    pos = torch.arange(pix.shape[0], device=dev) - (torch.cumsum(counts, 0) - counts)[seg]

    def transmittance(a: Tensor) -> tuple[Tensor, Tensor]:
        """T before every pair and T_final per segment for per-pair alphas ``a``."""
        om = torch.ones(nseg, lmax, dtype=dt, device=dev).index_put((seg, pos), 1.0 - a)
        incl = torch.cumprod(om, dim=1)
        excl = torch.cat([torch.ones(nseg, 1, dtype=dt, device=dev), incl[:, :-1]], dim=1)
        return excl[seg, pos], incl[:, -1]

    with torch.no_grad():  # early termination: a prefix of every pixel's list (T decreases)
        t_before, _ = transmittance(alpha)
        keep = t_before * (1.0 - alpha) >= MIN_TRANS
    alpha_k = torch.where(keep, alpha, torch.zeros_like(alpha))
    t_before, t_seg = transmittance(alpha_k)
    w = alpha_k * t_before

    color = torch.zeros(hw, 3, dtype=dt, device=dev).index_add(0, pix, w[:, None] * colours[gid])
    dsum = torch.zeros(hw, dtype=dt, device=dev).index_add(0, pix, w * depths[gid])
    t_final = torch.ones(hw, dtype=dt, device=dev).index_put((upix,), t_seg)
    max_weight = torch.zeros(n, dtype=dt, device=dev).scatter_reduce(0, gid, w.detach(), "amax")
    n_pixels = torch.bincount(gid[keep], minlength=n).to(torch.int32)
    return (color.reshape(height, width, 3), dsum.reshape(height, width), t_final.reshape(height, width),
            max_weight, n_pixels)


# ---------------------------------------------------------------------------------------------
# Compiled kernel
# ---------------------------------------------------------------------------------------------


class _Raster3DGSCpp(torch.autograd.Function):
    """autograd wrapper of the C++ kernel (forward and hand-written backward)."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colours, depths, radii, valid, width, height, ext):
        args = [t.detach().contiguous() for t in (means2d, conics, opacities, colours, depths, radii)]
        color, dsum, t_final, last, wmax, npix, toff, tids, goff, gslots, rows = ext.forward(
            *args, valid.contiguous(), width, height
        )
        # rows: per (tile, Gaussian) pair the tile rows where it was blended; the backward
        # evaluates only those (same gradients, less work; csrc/raster3dgs.cpp)
        ctx.save_for_backward(*args, t_final, last, toff, tids, goff, gslots, rows)
        ctx.ext = ext
        ctx.size = (width, height)
        ctx.mark_non_differentiable(wmax, npix)
        return color, dsum, t_final, wmax, npix

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_color, g_dsum, g_t, *_):
        width, height = ctx.size
        saved = ctx.saved_tensors
        gs = [g.contiguous() for g in (g_color, g_dsum, g_t)]
        d_m, d_q, d_o, d_c, d_d = ctx.ext.backward(*saved[:6], width, height, *saved[6:12], *gs, saved[12])
        return d_m, d_q, d_o, d_c, d_d, None, None, None, None, None


# ---------------------------------------------------------------------------------------------
# Public entry point
# ---------------------------------------------------------------------------------------------


def _validate(means2d, conics, opacities, colours, depths, radii, valid, width, height, background):
    check_tensor("means2d", means2d, (None, 2))
    n = means2d.shape[0]
    named = [("conics", conics, (None, 3)), ("opacities", opacities, (None,)), ("colours", colours, (None, 3)),
             ("depths", depths, (None,)), ("radii", radii, (None,))]
    for nm, t, shp in named:
        check_tensor(nm, t, shp)
        check_count(nm, t, n, "Gaussians")
    check_tensor("valid", valid, (None,), dtype=torch.bool)
    check_count("valid", valid, n, "Gaussians")
    check_tensor("background", background, (3,))
    check_same([("means2d", means2d)] + [(nm, t) for nm, t, _ in named] + [("background", background)])
    if valid.device != means2d.device:
        raise KernelInputError(f"valid is on {valid.device} but means2d is on {means2d.device}")
    if bool((radii < 0).any()):
        raise KernelInputError("radii must be >= 0 (box half-sizes in pixels from project_gaussians)")
    width, height = check_image_size(width, height)
    if width * height >= 2**31:
        raise KernelInputError(f"image {width}x{height} is too large (at most 2^31 pixels)")
    return width, height


def rasterize_3dgs(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colours: Tensor,
    depths: Tensor,
    radii: Tensor,
    valid: Tensor,
    width: int,
    height: int,
    *,
    background: Tensor,
    backend: str = "auto",
) -> Raster3DGSOutput:
    """Render M projected Gaussians with sorted front-to-back alpha compositing (3DGS).

    Args:
        means2d: (M,2) projected centres (pixels).  conics: (M,3) (a, b, c) of the inverse 2D
            covariance.  opacities: (M,) effective opacity (from project_gaussians).
        colours: (M,3) RGB.  depths: (M,) view depth of the centre: the sort key, and the value
            averaged into ``depth_sum`` (gradient flows only through the latter).
        radii: (M,) box half-size in pixels (no grad).  valid: (M,) bool.
        width, height: image size.  background: (3,) C_b.
        backend: "auto" | "cpp" | "torch".
    Returns:
        :class:`Raster3DGSOutput`.
    Raises:
        KernelInputError: wrong shapes/dtypes/devices, NaN/inf inputs, negative radii.
    """
    width, height = _validate(means2d, conics, opacities, colours, depths, radii, valid, width, height, background)
    kind, ext = resolve_backend(backend, means2d, conics, opacities, colours, depths, ext=_EXT)
    if kind == "cpp":
        color, dsum, t_final, wmax, npix = _Raster3DGSCpp.apply(
            means2d, conics, opacities, colours, depths, radii, valid, width, height, ext
        )
    else:
        color, dsum, t_final, wmax, npix = rasterize_3dgs_torch(
            means2d, conics, opacities, colours, depths, radii, valid, width, height
        )
    color = color + t_final[..., None] * background
    alpha = 1.0 - t_final
    covered = alpha > 0
    depth_expected = torch.where(covered, dsum / torch.where(covered, alpha, torch.ones_like(alpha)),
                                 torch.zeros_like(dsum))
    return Raster3DGSOutput(color=color, alpha=alpha, depth_sum=dsum, depth_expected=depth_expected,
                            max_weight=wmax, n_pixels=npix)


# ---------------------------------------------------------------------------------------------
# Benchmark scene
# ---------------------------------------------------------------------------------------------


def benchmark_case(size: int = 200, n: int = 20000, *, seed: int = 0, dtype=torch.float32,
                   sigma_px: tuple[float, float] = (0.5, 3.0)):
    """A reproducible stage-B scene for timing: ``n`` random Gaussians before a size x size camera.

    Gaussians have screen-space standard deviations in ``sigma_px`` (pixels; with the 0.1 px^2
    mip filter and cutoff 3.4 that is box radii of ~3-11 px), random rotations and anisotropy,
    opacities in [0.05, 0.95], depths in [2, 6]; projected with project_gaussians.
    Returns a dict of keyword arguments for :func:`rasterize_3dgs`; the differentiable inputs are
    leaves with ``requires_grad``.
    """
    from .projection import project_gaussians, screen_primitives

    K, V, means, scales, g = screen_primitives(size, n, seed, sigma_px, scale_dims=3)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opac = 0.05 + 0.9 * torch.rand(n, generator=g, dtype=torch.float64)
    proj = project_gaussians(means.to(dtype), quats.to(dtype), scales.to(dtype), opac.to(dtype), V.to(dtype),
                             K.to(dtype), size, size)
    leaf = lambda t: t.detach().clone().requires_grad_(True)  # noqa: E731
    return dict(
        means2d=leaf(proj.means2d),
        conics=leaf(proj.conics),
        opacities=leaf(proj.opacities),
        colours=leaf(torch.rand(n, 3, generator=g, dtype=torch.float64).to(dtype)),
        depths=leaf(proj.depths),
        radii=proj.radii.detach(),
        valid=proj.valid,
        width=size,
        height=size,
        background=torch.tensor([1.0, 1.0, 1.0], dtype=dtype),
    )
