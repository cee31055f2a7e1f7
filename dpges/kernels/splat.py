"""DP-GES transmittance-modulated, sort-free Gaussian splatting.

Spec §4.3, §5.1 G3, §5.2 G3'. The public :func:`gaussian_splat` validates its inputs and
dispatches to the compiled kernel (``_splat_cpp``) or to :func:`gaussian_splat_reference`.

Model, per pixel centre x = (i + 0.5, j + 0.5), for Gaussian i with d = x - mean2d_i:

* considered iff valid_i and |d|_inf <= radii_i (the square box, both axes);
* alpha_i = opacity_i exp(-0.5 (a dx^2 + 2 b dx dy + c dy^2)); contributes iff alpha_i >= 1/255
  (no 0.99 clamp, METHOD.md §2.2) and depth_i < d_cull(x) (the culling indicator 1_dt, METHOD.md §4.3);
* t_s = T_m with m = #{j in 1..K-1 : D~_j(x) <= depth_i} (margin-adjusted thresholds, §12-A2);
* C_G = sum_i c_i alpha_i t_s, W_G = sum_i alpha_i t_s (order-free sums).

Gradients reach means2d, conics, opacities, colours and (unless ``trans_grad=False``, the
"w/o trans. grad" ablation) ``trans``: dL/dT_m += alpha (c . dL/dC_G + dL/dW_G). The discrete
choices (which pairs, m) carry no gradient.

Memory of the reference: one row per (Gaussian, pixel-in-box) pair (~30 floats each), so it
grows with the total box area; accepted for a reference. On CUDA tensors the index_add sums
are atomic, hence not bit-deterministic unless ``torch.use_deterministic_algorithms(True)``;
on the CPU they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ._build import resolve_backend
from .peel import EXT, MIN_G, box_pixel_pairs, pixel_centres
from .validate import KernelInputError, check_count, check_same, check_tensor

__all__ = ["SplatOutput", "gaussian_splat", "gaussian_splat_reference"]


@dataclass
class SplatOutput:
    """Per-pixel sums of the Gaussian pass (H x W image)."""

    color: Tensor
    """(H,W,3) C_G = sum_i 1[d_i < d_cull] c_i alpha_i t_s  [differentiable]."""
    weight: Tensor
    """(H,W) W_G = sum_i 1[d_i < d_cull] alpha_i t_s  [differentiable]."""
    score: Tensor | None = None
    """(M,) max over pixels of max_ch|c_i| alpha_i t_s / (1 + W_G) (if return_score), no grad."""


def _validate(means2d, conics, opacities, colours, depths, radii, valid, trans, depths_adj, d_cull):
    check_tensor("means2d", means2d, (None, 2))
    m = means2d.shape[0]
    check_tensor("conics", conics, (None, 3))
    check_tensor("opacities", opacities, (None,))
    check_tensor("colours", colours, (None, 3))
    check_tensor("depths", depths, (None,))
    check_tensor("radii", radii, (None,))
    check_tensor("valid", valid, (None,), dtype=torch.bool)
    for nm, t in (("conics", conics), ("opacities", opacities), ("colours", colours), ("depths", depths),
                  ("radii", radii), ("valid", valid)):
        check_count(nm, t, m, "Gaussians (rows of means2d)")
    check_tensor("trans", trans, (None, None, None))
    h, w, k1 = trans.shape
    if k1 < 2 or h == 0 or w == 0:
        raise KernelInputError(f"trans must have shape (H, W, K+1) with H, W >= 1 and K >= 1, got {tuple(trans.shape)}")
    check_tensor("depths_adj", depths_adj, (h, w, k1 - 1), allow_pos_inf=True)
    check_tensor("d_cull", d_cull, (h, w), allow_pos_inf=True)
    check_same([("means2d", means2d), ("conics", conics), ("opacities", opacities), ("colours", colours),
                ("depths", depths), ("radii", radii), ("trans", trans), ("depths_adj", depths_adj),
                ("d_cull", d_cull)])
    check_same([("means2d", means2d), ("valid", valid)], dtype=False)
    if radii.numel() and bool((radii < 0).any()):
        raise KernelInputError("radii must be >= 0")


def gaussian_splat(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colours: Tensor,
    depths: Tensor,
    radii: Tensor,
    valid: Tensor,
    trans: Tensor,
    depths_adj: Tensor,
    d_cull: Tensor,
    *,
    trans_grad: bool = True,
    return_score: bool = False,
    backend: str = "auto",
) -> SplatOutput:
    """Sort-free Gaussian pass modulated by the peeled surfel transmittance.

    Args:
        means2d: (M,2), conics: (M,3), opacities: (M,), depths: (M,), radii: (M,), valid: (M,) bool:
            from :func:`~dpges.kernels.projection.project_gaussians`.
        colours: (M,3) per-Gaussian colour for this view.
        trans: (H,W,K+1), depths_adj: (H,W,K), d_cull: (H,W): from :func:`~dpges.kernels.peel.surfel_peel`.
        trans_grad: propagate gradients into ``trans``.
        return_score: also compute the pruning score.
        backend: "auto" | "cpp" | "torch".
    Returns:
        :class:`SplatOutput` (formulas in the module doc).
    """
    _validate(means2d, conics, opacities, colours, depths, radii, valid, trans, depths_adj, d_cull)
    kind, _ = resolve_backend(backend, means2d, conics, opacities, colours, depths, radii, valid, trans,
                              depths_adj, d_cull, ext=EXT)
    args = (means2d, conics, opacities, colours, depths, radii, valid, trans, depths_adj, d_cull)
    if kind == "cpp":
        from ._splat_cpp import gaussian_splat_cpp

        return gaussian_splat_cpp(*args, trans_grad=trans_grad, return_score=return_score)
    return gaussian_splat_reference(*args, trans_grad=trans_grad, return_score=return_score)


def gaussian_splat_reference(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colours: Tensor,
    depths: Tensor,
    radii: Tensor,
    valid: Tensor,
    trans: Tensor,
    depths_adj: Tensor,
    d_cull: Tensor,
    *,
    trans_grad: bool = True,
    return_score: bool = False,
) -> SplatOutput:
    """Vectorised PyTorch reference of :func:`gaussian_splat` (no validation; autograd backward).

    Pairs (Gaussian, pixel) come from the square boxes; the contribution test and the layer
    index m are decided without grad, then alpha and t_s are recomputed with grad on the kept
    pairs and summed per pixel with index_add.
    """
    H, W, K1 = trans.shape
    K = K1 - 1
    HW = H * W
    dev, dt = means2d.device, means2d.dtype
    Tflat = trans.reshape(HW, K1)
    if not trans_grad:
        Tflat = Tflat.detach()

    def alpha_of(prim: Tensor, pix: Tensor, m2: Tensor, con: Tensor, op: Tensor) -> Tensor:
        x, y = pixel_centres(pix, W, dt)
        dx = x - m2[prim, 0]
        dy = y - m2[prim, 1]
        a, b, c = con[prim, 0], con[prim, 1], con[prim, 2]
        return op[prim] * torch.exp(-0.5 * (a * dx * dx + 2.0 * b * dx * dy + c * dy * dy))

    with torch.no_grad():
        prim, pix = box_pixel_pairs(means2d, radii, radii, valid, W, H)
        al = alpha_of(prim, pix, means2d, conics, opacities)
        d = depths[prim]
        keep = (al >= MIN_G) & (d < d_cull.reshape(HW)[pix])  # 1_dt (METHOD.md §4.3)
        prim, pix, d = prim[keep], pix[keep], d[keep]
        if K > 1:
            # t_s lookup on margin-adjusted depths (METHOD.md §12-A2): m = #{j < K : D~_j <= d}.
            layer = (depths_adj.reshape(HW, K)[pix, : K - 1] <= d[:, None]).sum(1)
        else:
            layer = torch.zeros_like(pix)

    alpha = alpha_of(prim, pix, means2d, conics, opacities)
    t = Tflat[pix, layer]
    wgt = alpha * t
    color = torch.zeros(HW, 3, dtype=dt, device=dev).index_add(0, pix, colours[prim] * wgt[:, None])
    weight = torch.zeros(HW, dtype=dt, device=dev).index_add(0, pix, wgt)

    score = None
    if return_score:
        with torch.no_grad():
            val = colours[prim].detach().abs().amax(1) * wgt.detach() / (1.0 + weight.detach()[pix])
            score = torch.zeros(means2d.shape[0], dtype=dt, device=dev).scatter_reduce(
                0, prim, val, reduce="amax", include_self=True
            )
    return SplatOutput(color=color.reshape(H, W, 3), weight=weight.reshape(H, W), score=score)
