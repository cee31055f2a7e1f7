"""The DP-GES losses (METHOD.md §7) and the 2DGS stage-A regularisers.

L = L_rgb + λ1 L_s + λ2 L_scale + λ3 L_t (+ L_geo)

* L_rgb   = (1 − λ_dssim) L1(C, I) + λ_dssim (1 − SSIM(C, I)),  λ_dssim = 0.2, SSIM 11x11/σ 1.5.
* L_s     = L1(C_s, I): the surfels alone fit the coarse appearance.
* L_scale = mean_i exp((s̃_u + s̃_v)/2) = mean_i sqrt(s_u s_v) over surfels.
* L_t     = (1/HW) Σ_x M(x) (1 − T_K(x))²,  M = 1[n_layers ≥ 2].
* Geometry (optional, METHOD.md §7 reconstruction): L_sd = mean |D_s − D_r|, L_sn = mean(1 − N_s·N_r),
  L_sdn = mean(1 − N_s·V(D_s)) over pixels with 1 − T_K > 0.5; L_geo = λ4 L_sd + λ5 L_sn + λ6 L_sdn.
"""

from __future__ import annotations

import torch

from dpges.kernels.geometry import depth_to_normal
from dpges.kernels.ssim import l1_ssim


def l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().mean()


def rgb_loss(render: torch.Tensor, gt: torch.Tensor, lambda_dssim: float = 0.2, backend: str = "auto") -> torch.Tensor:
    """(1 − λ) L1 + λ (1 − SSIM); images (H,W,3).  Both terms come from one compiled op on CPU
    (``dpges.kernels.ssim.l1_ssim``; ``backend="torch"``: the reference ops)."""
    if lambda_dssim <= 0:
        return (1.0 - lambda_dssim) * l1(render, gt)
    l1_term, ssim_term = l1_ssim(render, gt, backend=backend)
    return (1.0 - lambda_dssim) * l1_term + lambda_dssim * (1.0 - ssim_term)


def surfel_scale_loss(log_scales: torch.Tensor) -> torch.Tensor:
    """L_scale = mean exp((s̃_u + s̃_v)/2); ``log_scales`` (N,2).  0 for no surfels."""
    if log_scales.shape[0] == 0:
        return log_scales.sum() * 0.0
    return torch.exp(0.5 * (log_scales[:, 0] + log_scales[:, 1])).mean()


def transmittance_loss(t_last: torch.Tensor, n_layers: torch.Tensor) -> torch.Tensor:
    """L_t = mean over all pixels of 1[n_layers ≥ 2] (1 − T_K)²; ``t_last`` (H,W), ``n_layers`` (H,W)."""
    mask = (n_layers >= 2).to(t_last.dtype)
    return (mask * (1.0 - t_last) ** 2).mean()


def normal_consistency_loss(normal: torch.Tensor, depth_normal: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """2DGS normal consistency: mean_x w(x) (1 − n(x)·ñ(x)); normals (H,W,3), weight (H,W) (detached alpha)."""
    return (weight * (1.0 - (normal * depth_normal).sum(-1))).mean()


def geometry_losses(depth: torch.Tensor, normal: torch.Tensor, t_last: torch.Tensor, depth_ref: torch.Tensor,
                    normal_ref: torch.Tensor, depth_normal: torch.Tensor) -> dict[str, torch.Tensor]:
    """L_sd, L_sn, L_sdn on pixels where the surfels cover (1 − T_K > 0.5) and a reference exists."""
    valid = ((1.0 - t_last.detach()) > 0.5) & (depth_ref > 0)
    n = valid.sum().clamp(min=1).to(depth.dtype)
    v = valid.to(depth.dtype)
    n_unit = torch.nn.functional.normalize(normal, dim=-1)
    return {
        "sd": ((depth - depth_ref).abs() * v).sum() / n,
        "sn": ((1.0 - (n_unit * normal_ref).sum(-1)) * v).sum() / n,
        "sdn": ((1.0 - (n_unit * depth_normal).sum(-1)) * v).sum() / n,
    }


def geo_loss(depth: torch.Tensor, normal: torch.Tensor, t_last: torch.Tensor, depth_ref: torch.Tensor,
             normal_ref: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor,
             weights: tuple[float, float, float]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_geo = λ4 L_sd + λ5 L_sn + λ6 L_sdn (METHOD.md §7, §12-A20).

    Args:
        depth: (H,W) D_s = Σ A_k T_{k−1} D_k / max(1 − T_K, 1e-6) (the peel's ``depth`` map).
        normal: (H,W,3) N_s = Σ A_k T_{k−1} n_k, world space, facing the camera (the peel's ``normal``).
        t_last: (H,W) T_K (detached inside: it only selects the pixels).
        depth_ref, normal_ref: (H,W), (H,W,3) the stage-A 2DGS maps D_r, N_r (0 where empty).
        viewmat: (4,4) world->camera.  K: (3,3).  weights: (λ4, λ5, λ6).
    Returns:
        (L_geo, {"sd", "sn", "sdn"}); V(D_s) = :func:`~dpges.kernels.geometry.depth_to_normal`,
        differentiable in D_s (its 1-pixel border is 0 and adds a constant only).
    """
    parts = geometry_losses(depth, normal, t_last, depth_ref, normal_ref, depth_to_normal(depth, viewmat, K))
    l4, l5, l6 = weights
    return l4 * parts["sd"] + l5 * parts["sn"] + l6 * parts["sdn"], parts
