"""DP-GES surfel depth peeling: the K nearest surfel fragments per pixel and their composite.

Spec §4.1-4.2, §5.1 S3, §5.2 S3'. The public :func:`surfel_peel` validates its inputs and
dispatches to the compiled kernel (``_peel_cpp``) or to :func:`surfel_peel_reference`, the
readable, vectorised PyTorch specification used as the test oracle.

Model, per pixel centre x = (i + 0.5, j + 0.5):

* surfel n is *considered* iff ``valid[n]`` and |x - means2d[n]| <= radii[n] on both axes (the
  box is conservative, so this only saves work);
* it yields one fragment iff p2 != 0, z >= near and G = exp(-(u^2+v^2)/2) >= 1/255
  (support G >= 1/255, METHOD.md §12-A1), with the 2DGS ray-splat intersection (see
  :func:`ray_splat`);
* layers 1..K are the K smallest fragments under the lexicographic key (z, n) (METHOD.md §4.1);
* A_k = min(1, w G_k), T_0 = 1, T_k = T_{k-1} (1 - A_k), C_s = sum_k A_k T_{k-1} C_k + T_K C_b;
  missing layers have A = 0, D = +inf, id = -1 (METHOD.md §12-A18);
* D~_k = D_k + eps_{id_k}, made monotone by a running max (METHOD.md §4.3, §12-A2/A3);
  k* = the first k with T_k == 0, else K; d_cull = D~_{k*}.

Memory of the reference: it materialises every (surfel, pixel-in-box) pair (about 40 floats
each), i.e. it grows with the total screen area of the surfel boxes. That is accepted for a
reference; the compiled kernel uses a k-buffer per pixel instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ._build import EXTENSIONS, resolve_backend
from .constants import MIN_ALPHA, NEAR, NUM_LAYERS, RIM_WEIGHT
from .validate import (
    KernelInputError,
    check_count,
    check_image_size,
    check_num_layers,
    check_positive,
    check_same,
    check_tensor,
)

__all__ = ["PeelOutput", "surfel_peel", "surfel_peel_reference", "ray_splat", "box_pixel_pairs", "MIN_G"]

#: Support / alpha threshold 1/255 (GES, 2DGS, 3DGS; docs/METHOD.md).
MIN_G = MIN_ALPHA

#: Compiled extension shared by the peel and the splat.
EXT = ("dpges_peel_splat", EXTENSIONS["dpges_peel_splat"])


@dataclass
class PeelOutput:
    """Per-pixel results of the surfel peel (H x W image, K layers)."""

    color: Tensor
    """(H,W,3) C_s = sum_k A_k T_{k-1} C_k + T_K C_b  [differentiable]."""
    trans: Tensor
    """(H,W,K+1) T_0..T_K (T_0 = 1)  [differentiable]."""
    alphas: Tensor
    """(H,W,K) A_k = min(1, w G_k), 0 for missing layers  [differentiable]."""
    ids: Tensor
    """(H,W,K) int32 surfel index, -1 for missing."""
    depths: Tensor
    """(H,W,K) raw fragment depths D_k (+inf missing), no grad."""
    depths_adj: Tensor
    """(H,W,K) D~_k = cummax(D_k + eps_{id_k}), +inf missing, no grad."""
    d_cull: Tensor
    """(H,W) D~_{k*}; +inf if that layer is missing, no grad."""
    n_layers: Tensor
    """(H,W) int32 min(#fragments, K)."""
    depth: Tensor | None = None
    """(H,W) D_s = sum A_k T_{k-1} D_k / max(1 - T_K, 1e-6) (if return_maps)  [differentiable]."""
    normal: Tensor | None = None
    """(H,W,3) N_s = sum A_k T_{k-1} n_{id_k} (if return_maps and normals given)  [differentiable]."""


def box_pixel_pairs(
    means2d: Tensor, rx: Tensor, ry: Tensor, mask: Tensor, width: int, height: int
) -> tuple[Tensor, Tensor]:
    """All (primitive, pixel) pairs with the pixel centre inside the primitive's box.

    A pair (n, j*W + i) is listed iff mask[n] and |i + 0.5 - means2d[n,0]| <= rx[n] and
    |j + 0.5 - means2d[n,1]| <= ry[n] (evaluated in the tensors' dtype).

    Args:
        means2d: (N,2).  rx, ry: (N,) half-extents.  mask: (N,) bool.  width, height: image size.
    Returns:
        (prim, pix): (P,) int64 each, ordered by primitive, then row, then column.
    """
    dev = means2d.device
    idx = torch.nonzero(mask, as_tuple=False).flatten()
    if idx.numel() == 0:
        e = torch.zeros(0, dtype=torch.long, device=dev)
        return e, e
    m = means2d[idx].detach()
    rxi, ryi = rx[idx].detach(), ry[idx].detach()
    # Candidate index ranges (one pixel of slack each side), clipped to the image; the exact
    # inclusive test below decides.
    x0 = torch.clamp(torch.floor(m[:, 0] - rxi - 0.5) - 1, 0, width).long()
    x1 = torch.clamp(torch.ceil(m[:, 0] + rxi - 0.5) + 1, -1, width - 1).long()
    y0 = torch.clamp(torch.floor(m[:, 1] - ryi - 0.5) - 1, 0, height).long()
    y1 = torch.clamp(torch.ceil(m[:, 1] + ryi - 0.5) + 1, -1, height - 1).long()
    nx = torch.clamp(x1 - x0 + 1, min=0)
    ny = torch.clamp(y1 - y0 + 1, min=0)
    cnt = nx * ny
    total = int(cnt.sum())
    if total == 0:
        e = torch.zeros(0, dtype=torch.long, device=dev)
        return e, e
    local_prim = torch.repeat_interleave(torch.arange(idx.numel(), device=dev), cnt)
    start = torch.cumsum(cnt, 0) - cnt
    off = torch.arange(total, device=dev) - start[local_prim]
    nxp = nx[local_prim]
    ix = x0[local_prim] + off % nxp
    iy = y0[local_prim] + torch.div(off, nxp, rounding_mode="floor")
    dt = means2d.dtype
    inside = ((ix.to(dt) + 0.5 - m[local_prim, 0]).abs() <= rxi[local_prim]) & (
        (iy.to(dt) + 0.5 - m[local_prim, 1]).abs() <= ryi[local_prim]
    )
    prim = idx[local_prim][inside]
    pix = (iy * width + ix)[inside]
    return prim, pix


def pixel_centres(pix: Tensor, width: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Flat pixel index j*W + i -> centre (i + 0.5, j + 0.5)."""
    x = (pix % width).to(dtype) + 0.5
    y = torch.div(pix, width, rounding_mode="floor").to(dtype) + 0.5
    return x, y


def ray_splat(M: Tensor, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """2DGS ray-splat intersection at pixel centres (METHOD.md §2.1).

    Args:
        M: (P,3,3) transmats with rows T_u, T_v, T_w.  x, y: (P,) pixel coordinates.
    Returns:
        u, v, z, G, p2: each (P,). k = x T_w - T_u, l = y T_w - T_v, p = k x l,
        (u, v) = (p0/p2, p1/p2), z = u T_w0 + v T_w1 + T_w2, G = exp(-(u^2 + v^2)/2).
        Entries with p2 == 0 are inf/NaN: the caller must drop them.
    """
    Tu, Tv, Tw = M[:, 0], M[:, 1], M[:, 2]
    k = x[:, None] * Tw - Tu
    l = y[:, None] * Tw - Tv
    p = torch.linalg.cross(k, l, dim=-1)
    u = p[:, 0] / p[:, 2]
    v = p[:, 1] / p[:, 2]
    z = u * Tw[:, 0] + v * Tw[:, 1] + Tw[:, 2]
    G = torch.exp(-0.5 * (u * u + v * v))
    return u, v, z, G, p[:, 2]


def _validate(transmats, colours, eps, means2d, radii, valid, width, height, background, num_layers, w, near, normals):
    check_tensor("transmats", transmats, (None, 3, 3))
    n = transmats.shape[0]
    check_tensor("colours", colours, (None, 3))
    check_tensor("eps", eps, (None,))
    check_tensor("means2d", means2d, (None, 2))
    check_tensor("radii", radii, (None, 2))
    check_tensor("valid", valid, (None,), dtype=torch.bool)
    for nm, t in (("colours", colours), ("eps", eps), ("means2d", means2d), ("radii", radii), ("valid", valid)):
        check_count(nm, t, n, "surfels (rows of transmats)")
    check_tensor("background", background, (3,))
    group = [("transmats", transmats), ("colours", colours), ("eps", eps), ("means2d", means2d),
             ("radii", radii), ("background", background)]
    if normals is not None:
        check_tensor("normals", normals, (None, 3))
        check_count("normals", normals, n, "surfels (rows of transmats)")
        group.append(("normals", normals))
    check_same(group)
    check_same([("transmats", transmats), ("valid", valid)], dtype=False)
    if radii.numel() and bool((radii < 0).any()):
        raise KernelInputError("radii must be >= 0")
    check_image_size(width, height)
    check_num_layers(num_layers)
    check_positive("w", w)
    check_positive("near", near, allow_zero=True)


def surfel_peel(
    transmats: Tensor,
    colours: Tensor,
    eps: Tensor,
    means2d: Tensor,
    radii: Tensor,
    valid: Tensor,
    width: int,
    height: int,
    *,
    background: Tensor,
    num_layers: int = NUM_LAYERS,
    w: float = RIM_WEIGHT,
    near: float = NEAR,
    normals: Tensor | None = None,
    return_maps: bool = False,
    backend: str = "auto",
) -> PeelOutput:
    """Peel the ``num_layers`` nearest surfel fragments per pixel and composite them.

    Args:
        transmats: (N,3,3) from :func:`~dpges.kernels.projection.project_surfels`.
        colours: (N,3) per-surfel colour for this view.
        eps: (N,) depth margins epsilon.
        means2d: (N,2), radii: (N,2), valid: (N,) bool: the screen boxes.
        width, height: image size.
        background: (3,) C_b.
        num_layers: K (1..4).  w: opacity modulation, A = min(1, w G).  near: fragment near plane.
        normals: (N,3) world-space normals for the normal map (optional).
        return_maps: also compute the depth (and, with normals, the normal) map.
        backend: "auto" | "cpp" | "torch" (see :func:`~dpges.kernels._build.resolve_backend`).
    Returns:
        :class:`PeelOutput` (formulas in the module doc).
    """
    _validate(transmats, colours, eps, means2d, radii, valid, width, height, background, num_layers, w, near, normals)
    kind, _ = resolve_backend(backend, transmats, colours, eps, means2d, radii, valid, background, ext=EXT)
    kw = dict(background=background, num_layers=num_layers, w=w, near=near, normals=normals, return_maps=return_maps)
    if kind == "cpp":
        from ._peel_cpp import surfel_peel_cpp

        return surfel_peel_cpp(transmats, colours, eps, means2d, radii, valid, width, height, **kw)
    return surfel_peel_reference(transmats, colours, eps, means2d, radii, valid, width, height, **kw)


def surfel_peel_reference(
    transmats: Tensor,
    colours: Tensor,
    eps: Tensor,
    means2d: Tensor,
    radii: Tensor,
    valid: Tensor,
    width: int,
    height: int,
    *,
    background: Tensor,
    num_layers: int = NUM_LAYERS,
    w: float = RIM_WEIGHT,
    near: float = NEAR,
    normals: Tensor | None = None,
    return_maps: bool = False,
) -> PeelOutput:
    """Vectorised PyTorch reference of :func:`surfel_peel` (no input validation; autograd backward).

    Steps: (1) list (surfel, pixel) pairs from the boxes; (2) without grad, intersect and keep
    fragments; (3) sort fragments by (pixel, z, id) with stable sorts and keep the first K per
    pixel (rank = position minus the pixel's start in the sorted list); (4) recompute the kept
    fragments' u, v, G, z with grad and scatter them into dense (H*W, K) layers; (5) the
    composite. Only the discrete choices of step (3) are made without grad (METHOD.md §4.4).
    """
    H, W, K = height, width, num_layers
    HW = H * W
    dev, dt = transmats.device, transmats.dtype

    with torch.no_grad():
        prim, pix = box_pixel_pairs(means2d, radii[:, 0], radii[:, 1], valid, W, H)
        x, y = pixel_centres(pix, W, dt)
        _, _, z, G, p2 = ray_splat(transmats.detach()[prim], x, y)
        keep = (p2 != 0) & (z >= near) & (G >= MIN_G)  # NaN z/G compare False: dropped too
        prim, pix, z = prim[keep], pix[keep], z[keep]
        # Lexicographic (pixel, z, id): stable sorts from the least significant key up.
        o = torch.argsort(prim, stable=True)
        prim, pix, z = prim[o], pix[o], z[o]
        o = torch.argsort(z, stable=True)
        prim, pix, z = prim[o], pix[o], z[o]
        o = torch.argsort(pix, stable=True)
        prim, pix, z = prim[o], pix[o], z[o]
        counts = torch.bincount(pix, minlength=HW)
        start = torch.cumsum(counts, 0) - counts
        rank = torch.arange(pix.numel(), device=dev) - start[pix]
        sel = rank < K
        s_prim, s_pix, s_rank = prim[sel], pix[sel], rank[sel]
        slot = s_pix * K + s_rank
        n_layers = torch.clamp(counts, max=K).to(torch.int32).reshape(H, W)

    # Differentiable per-layer quantities of the kept fragments.
    xs, ys = pixel_centres(s_pix, W, dt)
    _, _, z_k, G_k, _ = ray_splat(transmats[s_prim], xs, ys)
    wG = w * G_k
    A_k = torch.where(wG < 1, wG, torch.ones_like(wG))  # clamp gate: grad only where w G < 1 (§5.2 S3')
    A = torch.zeros(HW * K, dtype=dt, device=dev).index_put((slot,), A_k).reshape(HW, K)
    C = torch.zeros(HW * K, 3, dtype=dt, device=dev).index_put((slot,), colours[s_prim]).reshape(HW, K, 3)

    with torch.no_grad():
        ids = torch.full((HW * K,), -1, dtype=torch.int32, device=dev).index_put((slot,), s_prim.to(torch.int32))
        inf = torch.full((HW * K,), float("inf"), dtype=dt, device=dev)
        depths = inf.index_put((slot,), z_k.detach())
        # Margins on every threshold (METHOD.md §12-A2), each layer with its own surfel's eps (A3).
        adj = inf.index_put((slot,), z_k.detach() + eps.detach()[s_prim])
        depths = depths.reshape(HW, K)
        depths_adj = torch.cummax(adj.reshape(HW, K), dim=1).values

    Ts = [torch.ones(HW, dtype=dt, device=dev)]
    for k in range(K):
        Ts.append(Ts[-1] * (1 - A[:, k]))
    trans = torch.stack(Ts, dim=-1)  # (HW, K+1)
    wts = A * trans[:, :K]  # A_k T_{k-1}
    color = (wts[..., None] * C).sum(1) + trans[:, K : K + 1] * background

    with torch.no_grad():
        zero_t = trans.detach()[:, 1:] == 0
        kstar = torch.where(zero_t.any(1), torch.argmax(zero_t.to(torch.int8), dim=1), torch.full_like(counts, K - 1))
        d_cull = depths_adj.gather(1, kstar[:, None])[:, 0]

    depth_map = normal_map = None
    if return_maps:
        Z = torch.zeros(HW * K, dtype=dt, device=dev).index_put((slot,), z_k).reshape(HW, K)
        depth_map = ((wts * Z).sum(1) / torch.clamp(1 - trans[:, K], min=1e-6)).reshape(H, W)
        if normals is not None:
            Nl = torch.zeros(HW * K, 3, dtype=dt, device=dev).index_put((slot,), normals[s_prim]).reshape(HW, K, 3)
            normal_map = (wts[..., None] * Nl).sum(1).reshape(H, W, 3)

    return PeelOutput(
        color=color.reshape(H, W, 3),
        trans=trans.reshape(H, W, K + 1),
        alphas=A.reshape(H, W, K),
        ids=ids.reshape(H, W, K),
        depths=depths.reshape(H, W, K),
        depths_adj=depths_adj.reshape(H, W, K),
        d_cull=d_cull.reshape(H, W),
        n_layers=n_layers,
        depth=depth_map,
        normal=normal_map,
    )
