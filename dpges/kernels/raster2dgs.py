"""Sorted 2DGS rasterizer (stage A, METHOD.md §8.1): front-to-back alpha compositing of surfels.

The caller projects with :func:`dpges.kernels.projection.project_surfels` (``cutoff=3.0`` as in
2DGS) and evaluates the colours itself; this op composites.  Two implementations, one contract:
a PyTorch reference (:func:`rasterize_2dgs_torch`, autograd does the backward; device-agnostic)
and a C++17/OpenMP kernel with a hand-written backward (``csrc/raster2dgs.cpp``,
maths in ``csrc/raster2dgs_math.h``).  ``rasterize_2dgs(..., backend="auto")`` picks one.

Model, per pixel centre x = (i + 0.5, j + 0.5) and primitive g (transmat M_g with rows
T_u, T_v, T_w, projected centre m_g, opacity o_g):

* g is a candidate iff ``valid[g]`` and |x - m_g| <= (rx, ry) per axis, with
  (rx, ry) = max(radii_g, cutoff / sqrt(2)) (the projected disc's box, widened to the support of
  the low-pass filter at the same cutoff, as 2DGS's radius = max(extent, cutoff * FilterSize)).
* Candidates in increasing (depths[g], g) order (centre depth, ties by index).
* Ray-splat: k = x T_w - T_u, l = y T_w - T_v, p = k x l (skip if p2 == 0), (u, v) = (p0, p1)/p2.
* rho3 = u^2 + v^2, rho2 = 2 |x - m_g|^2 (2DGS low-pass fallback, FilterInvSquare = 2),
  rho = min(rho3, rho2), G = exp(-rho/2), alpha = min(0.99, o_g G).
* Fragment depth z = u T_w0 + v T_w1 + T_w2 if rho3 <= rho2, else T_w2 (= the centre depth; the
  gradient flows to M[2, 2]).  Skip if z < near or alpha < 1/255.
* T_1 = 1; T_next = T (1 - alpha); if T_next < 1e-4 the pixel stops and g is *not* blended
  (2DGS early termination); otherwise w = alpha T and T <- T_next.

Outputs (sums over the blended fragments i of a pixel):

* color = sum w_i c_i + T_final C_b;  alpha = 1 - T_final (= sum w_i).
* depth_sum = sum w_i z_i;  depth_expected = depth_sum / alpha (0 where alpha = 0), as 2DGS.
* depth_median = z of the last fragment blended while T > 0.5 (i.e. the first one after which
  T <= 0.5, or the last fragment if T never gets there); 0 where nothing is blended (2DGS).
* normal = sum w_i n_i in the space of ``normals`` (world space when they come from
  project_surfels, which is also the space of :func:`dpges.kernels.geometry.depth_to_normal`,
  so 2DGS's normal consistency 1 - n_render . n_depth compares like with like).
* distortion = sum_i w_i sum_{j<i} w_j (m_i - m_j)^2 with the normalised depth
  m = far/(far - near) (1 - near/z), computed in one pass with running sums
  (A = 1 - T, M1 = sum w m, M2 = sum w m^2:  D += w (m^2 A + M2 - 2 m M1)).  This is the form
  2DGS's CUDA code computes (squared differences; the paper writes |m_i - m_j|).
* n_contrib (H,W) int32 blended fragments; per primitive ``max_weight`` (max_pixels w) and
  ``n_pixels`` (pixels where it was blended) for pruning / screen-size criteria (no grad).

Gradients flow to transmats, colours, opacities, means2d (low-pass branch only: rho2 depends on
m), normals and background; ``depths``, ``radii`` and ``valid`` are discrete.  The alpha clamp
blocks the gradient where o G > 0.99 (the exact derivative; 2DGS's CUDA code ignores the clamp).

Densification statistic (2DGS ``viewspace_points``).  Pass ``means2d_grad_sink`` = zeros (N,2)
with ``requires_grad``; the op treats it as a screen-space translation of each primitive in
NDC units (pixel shift s * (W/2, H/2), at fixed depth: M[0,2] += z (W/2) s_x,
M[1,2] += z (H/2) s_y and m += (W/2, H/2) s), so its ``.grad`` is

    g = (W/2 (z dL/dM[0,2] + dL/dm_x),  H/2 (z dL/dM[1,2] + dL/dm_y)),   z = M[2,2].

The first term is exactly 2DGS's pseudo-gradient (``dL_dtransMat[2] * depth * 0.5 * W``); the
second adds the true gradient of the low-pass branch, which 2DGS overwrites and so drops (tiny
splats there never accumulate densification gradient).  NDC units keep 2DGS's threshold 2e-4
meaningful.  The sink's values are used (non-zero values do shift the primitives).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ._build import EXTENSIONS, resolve_backend
from .validate import KernelInputError, check_count, check_image_size, check_positive, check_same, check_tensor

__all__ = [
    "Raster2DGSOutput",
    "rasterize_2dgs",
    "rasterize_2dgs_torch",
    "pixel_boxes",
    "benchmark_case",
    "NEAR",
    "FAR",
    "CUTOFF",
]

MIN_ALPHA = 1.0 / 255.0
MAX_ALPHA = 0.99
MIN_TRANS = 1e-4
MEDIAN_T = 0.5
NEAR = 0.2
"""2DGS near plane (fragments with z < near are dropped; also the distortion's near)."""
FAR = 100.0
"""2DGS far value of the distortion's normalised depth."""
CUTOFF = 3.0
"""2DGS box cutoff (local radius of the disc box, and of the low-pass filter box)."""

_EXT = ("dpges_raster2dgs", EXTENSIONS["dpges_raster2dgs"])


@dataclass
class Raster2DGSOutput:
    """Result of :func:`rasterize_2dgs` (H x W image, N primitives)."""

    color: Tensor
    """(H,W,3) sum w c + T_final C_b  [differentiable]."""
    alpha: Tensor
    """(H,W) 1 - T_final  [differentiable]."""
    depth_sum: Tensor
    """(H,W) sum w z (2DGS's raw accumulated depth)  [differentiable]."""
    depth_expected: Tensor
    """(H,W) depth_sum / alpha, 0 where alpha == 0  [differentiable]."""
    depth_median: Tensor
    """(H,W) depth of the median fragment (T crosses 0.5), 0 if none  [differentiable]."""
    normal: Tensor
    """(H,W,3) sum w n, in the space of the input normals (world from project_surfels)  [differentiable]."""
    distortion: Tensor
    """(H,W) sum_i w_i sum_{j<i} w_j (m_i - m_j)^2, m = far/(far-near)(1 - near/z)  [differentiable]."""
    n_contrib: Tensor
    """(H,W) int32 number of blended fragments."""
    max_weight: Tensor
    """(N,) max over pixels of the blending weight w (0 if never blended); no grad."""
    n_pixels: Tensor
    """(N,) int32 number of pixels where the primitive was blended."""


# ---------------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------------


def _half_extents(radii: Tensor, cutoff: float) -> Tensor:
    """(N,2) box half-extents: the disc box widened to the low-pass support |d| <= cutoff/sqrt(2)."""
    return torch.clamp(radii.detach(), min=cutoff / math.sqrt(2.0))


def pixel_boxes(means2d: Tensor, half: Tensor, valid: Tensor, width: int, height: int) -> Tensor:
    """Integer pixel boxes of the candidates of every primitive.

    Pixel centre i + 0.5 lies in [m - r, m + r] iff ceil(m - r - 0.5) <= i <= floor(m + r - 0.5).
    Returns (N,4) int64 (x0, x1, y0, y1), inclusive, clipped to the image; empty boxes (x0 > x1)
    for invalid primitives.  The compiled kernel uses the same formula in the same precision.
    """
    m = means2d.detach()
    x0 = torch.clamp(torch.ceil(m[:, 0] - half[:, 0] - 0.5), min=0)
    x1 = torch.clamp(torch.floor(m[:, 0] + half[:, 0] - 0.5), max=width - 1)
    y0 = torch.clamp(torch.ceil(m[:, 1] - half[:, 1] - 0.5), min=0)
    y1 = torch.clamp(torch.floor(m[:, 1] + half[:, 1] - 0.5), max=height - 1)
    ok = valid & (x0 <= x1) & (y0 <= y1)
    boxes = torch.stack([x0, x1, y0, y1], -1).to(torch.int64)
    empty = torch.tensor([0, -1, 0, -1], dtype=torch.int64, device=boxes.device)
    return torch.where(ok[:, None], boxes, empty)


def _apply_sink(transmats: Tensor, means2d: Tensor, sink: Tensor | None, width: int, height: int):
    """Translate every primitive on screen by sink * (W/2, H/2) pixels at fixed depth (see module doc)."""
    if sink is None:
        return transmats, means2d
    scale = sink.new_tensor([0.5 * width, 0.5 * height])
    shift = sink * scale  # (N,2) pixels
    z = transmats[:, 2, 2].detach()
    zero = torch.zeros_like(z)
    delta = torch.stack(
        [
            torch.stack([zero, zero, z * shift[:, 0]], -1),
            torch.stack([zero, zero, z * shift[:, 1]], -1),
            torch.stack([zero, zero, zero], -1),
        ],
        1,
    )
    return transmats + delta, means2d + shift


# ---------------------------------------------------------------------------------------------
# PyTorch reference
# ---------------------------------------------------------------------------------------------


def _seg_exclusive_cumsum(values: Tensor, seg_start: Tensor) -> Tensor:
    """Exclusive cumulative sum within consecutive segments, in float64.

    ``values`` (P,) ordered by segment; ``seg_start`` (P,) index of each element's segment start.
    Computed as a global cumsum minus its value at the segment start; float64 keeps the
    cancellation error ~1e-16 * (global sum), negligible for the sizes used.
    """
    v = values.double()
    excl = torch.cumsum(v, 0) - v
    return excl - excl[seg_start]


def _fragments(transmats, opacities, means2d, depths, half, valid, width, height, near):
    """All candidate (pixel, primitive) pairs, sorted by (pixel, depth, index), evaluated.

    Returns a dict of (P,) tensors: pix (flat pixel index), pid, x, y, alpha, oG, G, z, use3d,
    rho2, rho3, frag (fragment exists: p2 != 0, z >= near, alpha >= 1/255).  Differentiable in
    alpha and z.  Used by the reference and by the tests (to find threshold bands).
    """
    n = transmats.shape[0]
    dev = transmats.device
    boxes = pixel_boxes(means2d, half, valid, width, height)
    nx = (boxes[:, 1] - boxes[:, 0] + 1).clamp(min=0)
    ny = (boxes[:, 3] - boxes[:, 2] + 1).clamp(min=0)
    cnt = nx * ny
    pid = torch.repeat_interleave(torch.arange(n, device=dev), cnt)
    start = torch.cumsum(cnt, 0) - cnt
    k = torch.arange(pid.shape[0], device=dev) - start[pid]
    col = boxes[pid, 0] + k % nx[pid]
    row = boxes[pid, 2] + torch.div(k, nx[pid], rounding_mode="floor")
    pix = row * width + col
    # Sort by (pixel, centre depth, index): rank primitives by (depth, index), then one int64 key.
    order = torch.sort(depths.detach(), stable=True).indices
    rank = torch.empty_like(order)
    rank[order] = torch.arange(n, device=dev)
    perm = torch.argsort(pix * max(n, 1) + rank[pid])
    pid, pix, col, row = pid[perm], pix[perm], col[perm], row[perm]

    dt = transmats.dtype
    x = col.to(dt) + 0.5
    y = row.to(dt) + 0.5
    M = transmats[pid]
    Tu, Tv, Tw = M[:, 0], M[:, 1], M[:, 2]
    kk = x[:, None] * Tw - Tu
    ll = y[:, None] * Tw - Tv
    p0 = kk[:, 1] * ll[:, 2] - kk[:, 2] * ll[:, 1]
    p1 = kk[:, 2] * ll[:, 0] - kk[:, 0] * ll[:, 2]
    p2 = kk[:, 0] * ll[:, 1] - kk[:, 1] * ll[:, 0]
    nonzero = p2 != 0
    p2s = torch.where(nonzero, p2, torch.ones_like(p2))
    u = p0 / p2s
    v = p1 / p2s
    rho3 = u * u + v * v
    mu = means2d[pid]
    dx = x - mu[:, 0]
    dy = y - mu[:, 1]
    rho2 = 2.0 * (dx * dx + dy * dy)
    use3d = rho3 <= rho2
    rho = torch.where(use3d, rho3, rho2)
    z = torch.where(use3d, u * Tw[:, 0] + v * Tw[:, 1] + Tw[:, 2], Tw[:, 2])
    G = torch.exp(-0.5 * rho)
    oG = opacities[pid] * G
    alpha = torch.clamp(oG, max=MAX_ALPHA)
    frag = nonzero & (z >= near) & (alpha >= MIN_ALPHA)
    return dict(pix=pix, pid=pid, x=x, y=y, alpha=alpha, oG=oG, G=G, z=z, use3d=use3d, rho2=rho2, rho3=rho3,
                frag=frag)


def _composite_torch(fr, colours, normals, background, n, width, height, near, far):
    """Front-to-back compositing of the evaluated pairs (see module doc)."""
    dt = colours.dtype
    dev = colours.device
    hw = width * height
    sel = fr["frag"]
    pix, pid, alpha, z = fr["pix"][sel], fr["pid"][sel], fr["alpha"][sel], fr["z"][sel]

    # T before / after each fragment from log(1 - alpha) (alpha <= 0.99, no log(0)).
    la = torch.log1p(-alpha)
    seg = torch.searchsorted(pix, pix)
    log_t = _seg_exclusive_cumsum(la, seg)
    t_next = torch.exp(log_t + la.double())
    keep = t_next >= MIN_TRANS  # early termination: a prefix of every pixel's list
    pix, pid, alpha, z, la, log_t = pix[keep], pid[keep], alpha[keep], z[keep], la[keep], log_t[keep]
    trans = torch.exp(log_t).to(dt)
    w = alpha * trans

    def scatter(vals: Tensor) -> Tensor:
        out = torch.zeros((hw,) + vals.shape[1:], dtype=dt, device=dev)
        return out.index_add(0, pix, vals)

    log_tf = torch.zeros(hw, dtype=torch.float64, device=dev).index_add(0, pix, la.double())
    t_final = torch.exp(log_tf).to(dt)
    color = scatter(w[:, None] * colours[pid]) + t_final[:, None] * background[None, :]
    normal = scatter(w[:, None] * normals[pid])
    depth_sum = scatter(w * z)

    m = far / (far - near) * (1.0 - near / z)
    seg = torch.searchsorted(pix, pix)
    m1 = _seg_exclusive_cumsum(w * m, seg).to(dt)
    m2 = _seg_exclusive_cumsum(w * m * m, seg).to(dt)
    dist = scatter(w * (m * m * (1.0 - trans) + m2 - 2.0 * m * m1))

    # Median: the last fragment blended while T > 0.5 (T of the first one is 1).
    pos = torch.arange(pix.shape[0], device=dev)
    cand = torch.where(trans.detach() > MEDIAN_T, pos, torch.full_like(pos, -1))
    med_pos = torch.full((hw,), -1, dtype=torch.int64, device=dev).scatter_reduce(0, pix, cand, "amax")
    has = med_pos >= 0
    z_pad = torch.cat([z, z.new_zeros(1)])
    median = torch.where(has, z_pad[torch.where(has, med_pos, pix.shape[0])], torch.zeros((), dtype=dt, device=dev))

    n_contrib = torch.bincount(pix, minlength=hw).to(torch.int32)
    max_weight = torch.zeros(n, dtype=dt, device=dev).scatter_reduce(0, pid, w.detach(), "amax")
    n_pixels = torch.bincount(pid, minlength=n).to(torch.int32)
    shp = (height, width)
    return (
        color.reshape(*shp, 3),
        (1.0 - t_final).reshape(shp),
        depth_sum.reshape(shp),
        median.reshape(shp),
        normal.reshape(*shp, 3),
        dist.reshape(shp),
        n_contrib.reshape(shp),
        max_weight,
        n_pixels,
    )


def rasterize_2dgs_torch(transmats, colours, opacities, depths, means2d, radii, normals, valid, width, height,
                         background, near=NEAR, far=FAR, cutoff=CUTOFF):
    """The PyTorch reference, on validated inputs; returns the raw output tuple
    (color, alpha, depth_sum, depth_median, normal, distortion, n_contrib, max_weight, n_pixels).
    Memory grows with the number of (pixel, primitive) box pairs."""
    half = _half_extents(radii, cutoff)
    fr = _fragments(transmats, opacities, means2d, depths, half, valid, width, height, near)
    return _composite_torch(fr, colours, normals, background, transmats.shape[0], width, height, near, far)


# ---------------------------------------------------------------------------------------------
# Compiled kernel
# ---------------------------------------------------------------------------------------------


class _Raster2DGSCpp(torch.autograd.Function):
    """autograd wrapper of the C++ kernel (forward and hand-written backward)."""

    @staticmethod
    def forward(ctx, transmats, colours, opacities, means2d, normals, background, ext, bins, width, height, near,
                far):
        M9 = transmats.detach().reshape(-1, 9).contiguous()
        args = [M9, colours.detach().contiguous(), opacities.detach().contiguous(), means2d.detach().contiguous(),
                normals.detach().contiguous(), background.detach().contiguous()]
        outs = ext.forward(*args, *bins, width, height, near, far)
        color, alpha, dsum, median, normal, dist, count, wmax, npix, t_final, last, med_pos, m1, m2, rows = outs
        # rows: per (tile, primitive) pair the tile rows with a blended fragment; the backward
        # evaluates only those (same gradients, less work; csrc/raster2dgs.cpp)
        ctx.save_for_backward(*args, *bins, t_final, last, med_pos, m1, m2, rows)
        ctx.ext = ext
        ctx.size = (width, height, near, far)
        ctx.mark_non_differentiable(count, wmax, npix)
        return color, alpha, dsum, median, normal, dist, count, wmax, npix

    @staticmethod
    def backward(ctx, g_color, g_alpha, g_dsum, g_median, g_normal, g_dist, *_):
        saved = ctx.saved_tensors
        width, height, near, far = ctx.size
        M9 = saved[0]
        t_final = saved[11]

        def grad(g, shape):
            if g is None:
                return torch.zeros(shape, dtype=M9.dtype)
            return g.contiguous()

        hw3, hw = (height, width, 3), (height, width)
        gs = [grad(g_color, hw3), grad(g_alpha, hw), grad(g_dsum, hw), grad(g_median, hw), grad(g_normal, hw3),
              grad(g_dist, hw)]
        d_M, d_c, d_o, d_m, d_n = ctx.ext.backward(*saved[:-1], *gs, width, height, near, far, saved[-1])
        d_bg = (t_final[..., None] * gs[0]).sum((0, 1))
        return d_M.reshape(-1, 3, 3), d_c, d_o, d_m, d_n, d_bg, None, None, None, None, None, None


def _rasterize_cpp(ext, transmats, colours, opacities, depths, means2d, radii, normals, valid, width, height,
                   background, near, far, cutoff):
    half = _half_extents(radii, cutoff).contiguous()
    bins = ext.bin(means2d.detach().contiguous(), half, depths.detach().contiguous(), valid.contiguous(), width,
                   height)
    return _Raster2DGSCpp.apply(transmats, colours, opacities, means2d, normals, background, ext, bins, width,
                                height, near, far)


# ---------------------------------------------------------------------------------------------
# Public entry point
# ---------------------------------------------------------------------------------------------


def _validate(transmats, colours, opacities, depths, means2d, radii, normals, valid, width, height, background,
              sink):
    check_tensor("transmats", transmats, (None, 3, 3))
    n = transmats.shape[0]
    named = [("colours", colours, (None, 3)), ("opacities", opacities, (None,)), ("depths", depths, (None,)),
             ("means2d", means2d, (None, 2)), ("radii", radii, (None, 2)), ("normals", normals, (None, 3))]
    for nm, t, shp in named:
        check_tensor(nm, t, shp)
        check_count(nm, t, n, "primitives")
    check_tensor("valid", valid, (None,), dtype=torch.bool)
    check_count("valid", valid, n, "primitives")
    check_tensor("background", background, (3,))
    tens = [("transmats", transmats)] + [(nm, t) for nm, t, _ in named] + [("background", background)]
    if sink is not None:
        check_tensor("means2d_grad_sink", sink, (None, 2))
        check_count("means2d_grad_sink", sink, n, "primitives")
        tens.append(("means2d_grad_sink", sink))
    check_same(tens)
    if valid.device != transmats.device:
        raise KernelInputError(f"valid is on {valid.device} but transmats is on {transmats.device}")
    if bool((radii < 0).any()):
        raise KernelInputError("radii must be >= 0 (half-extents in pixels from project_surfels)")
    return check_image_size(width, height)


def rasterize_2dgs(
    transmats: Tensor,
    colours: Tensor,
    opacities: Tensor,
    depths: Tensor,
    means2d: Tensor,
    radii: Tensor,
    normals: Tensor,
    valid: Tensor,
    width: int,
    height: int,
    *,
    background: Tensor,
    near: float = NEAR,
    far: float = FAR,
    cutoff: float = CUTOFF,
    means2d_grad_sink: Tensor | None = None,
    backend: str = "auto",
) -> Raster2DGSOutput:
    """Render N surfels (2D Gaussians) with sorted front-to-back alpha compositing (2DGS).

    Args:
        transmats: (N,3,3) ray-splat transforms from project_surfels (rows T_u, T_v, T_w).
        colours: (N,3) RGB per primitive.  opacities: (N,) activated opacity in [0, 1].
        depths: (N,) centre view depth, the sort key (no grad).
        means2d: (N,2) projected centres (pixels).  radii: (N,2) box half-extents (no grad),
            from project_surfels(..., cutoff=3.0).  normals: (N,3) (world space, facing the camera).
        valid: (N,) bool; invalid primitives are ignored.
        width, height: image size.
        background: (3,) C_b.  near: near plane (2DGS 0.2).  far: distortion far value (2DGS 100).
        cutoff: the box cutoff; the box is max(radii, cutoff/sqrt(2)) per axis (see module doc).
        means2d_grad_sink: optional (N,2) zeros with requires_grad; receives the 2DGS
            densification gradient in NDC units (module doc).
        backend: "auto" | "cpp" | "torch".
    Returns:
        :class:`Raster2DGSOutput`.
    Raises:
        KernelInputError: wrong shapes/dtypes/devices, NaN/inf inputs, negative radii.
    """
    width, height = _validate(transmats, colours, opacities, depths, means2d, radii, normals, valid, width, height,
                              background, means2d_grad_sink)
    near = check_positive("near", near)
    far = check_positive("far", far)
    if not far > near:
        raise KernelInputError(f"far ({far}) must be larger than near ({near})")
    cutoff = check_positive("cutoff", cutoff)
    transmats, means2d = _apply_sink(transmats, means2d, means2d_grad_sink, width, height)
    kind, ext = resolve_backend(backend, transmats, colours, ext=_EXT)
    args = (transmats, colours, opacities, depths, means2d, radii, normals, valid, width, height, background,
            near, far, cutoff)
    if kind == "cpp":
        outs = _rasterize_cpp(ext, *args)
    else:
        outs = rasterize_2dgs_torch(*args)
    color, alpha, dsum, median, normal, dist, count, wmax, npix = outs
    covered = alpha > 0
    depth_expected = torch.where(covered, dsum / torch.where(covered, alpha, torch.ones_like(alpha)),
                                 torch.zeros_like(dsum))
    return Raster2DGSOutput(color=color, alpha=alpha, depth_sum=dsum, depth_expected=depth_expected,
                            depth_median=median, normal=normal, distortion=dist, n_contrib=count, max_weight=wmax,
                            n_pixels=npix)


# ---------------------------------------------------------------------------------------------
# Benchmark scene
# ---------------------------------------------------------------------------------------------


def benchmark_case(size: int = 200, n: int = 20000, *, seed: int = 0, dtype=torch.float32,
                   sigma_px: tuple[float, float] = (0.5, 3.0)):
    """A reproducible 2DGS scene for timing: ``n`` random surfels in front of a size x size camera.

    Surfels have projected unit radii ``sigma_px`` (pixels, so the visible disc is ~3x that),
    random tilts up to 60 degrees, opacities in [0.05, 0.95], depths in [2, 6].
    Returns a dict of keyword arguments for :func:`rasterize_2dgs` (all leaf tensors that need
    gradients have ``requires_grad``), built with project_surfels(cutoff=3.0).
    """
    from .projection import project_surfels, screen_primitives

    K, V, means, scales, g = screen_primitives(size, n, seed, sigma_px, scale_dims=2)
    # Rotation: identity (facing the camera) tilted about a random in-plane axis.
    ang = math.radians(60.0) * torch.rand(n, generator=g, dtype=torch.float64)
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    quats = torch.stack([torch.cos(ang / 2), torch.sin(ang / 2) * torch.cos(phi), torch.sin(ang / 2) * torch.sin(phi),
                         torch.zeros_like(ang)], -1)
    proj = project_surfels(means.to(dtype), quats.to(dtype), scales.to(dtype), V.to(dtype), K.to(dtype), size, size,
                           cutoff=CUTOFF)
    leaf = lambda t: t.detach().clone().requires_grad_(True)  # noqa: E731
    return dict(
        transmats=leaf(proj.transmats),
        colours=leaf(torch.rand(n, 3, generator=g, dtype=torch.float64).to(dtype)),
        opacities=leaf((0.05 + 0.9 * torch.rand(n, generator=g, dtype=torch.float64)).to(dtype)),
        depths=proj.depths.detach(),
        means2d=leaf(proj.means2d),
        radii=proj.radii,
        normals=leaf(proj.normals),
        valid=proj.valid,
        width=size,
        height=size,
        background=torch.tensor([1.0, 1.0, 1.0], dtype=dtype),
    )
