"""Depth-map geometry: back-projection and the depth-to-normal operator V(D) (METHOD.md §7, 2DGS).

Used by 2DGS's normal-consistency loss in stage A (1 - n_render . V(D_surf)) and by the optional
L_geo of stage C.  Pure PyTorch, differentiable in the depth map; stage A's loss
(:func:`normal_consistency_from_depth`) also has a compiled kernel (``csrc/image_loss.cpp``).

Conventions (kernels contract): ``viewmat`` (4,4) world->camera, OpenCV axes; ``K`` (3,3);
pixel (i, j) is sampled at its centre (i + 0.5, j + 0.5); depth is view-space z.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ._build import resolve_backend
from ._image_loss_cpp import EXT, normal_consistency_cpp
from .validate import check_camera, check_same, check_tensor

__all__ = ["depth_to_points", "depth_to_normal", "normal_consistency_from_depth"]


def depth_to_points(depth: Tensor, viewmat: Tensor, K: Tensor) -> Tensor:
    """World-space points of a depth map.

    Args:
        depth: (H,W) view-space z per pixel.
        viewmat: (4,4) world->camera [R | t].  K: (3,3) intrinsics.
    Returns:
        (H,W,3) P = R^T (D K^-1 [i + 0.5, j + 0.5, 1]^T - t)  (the camera centre plus D times
        the pixel's ray with unit z).
    """
    check_tensor("depth", depth, (None, None))
    h, w = depth.shape
    check_camera(viewmat, K, w, h)
    check_same([("depth", depth), ("viewmat", viewmat), ("K", K)])
    dt, dev = depth.dtype, depth.device
    xs = torch.arange(w, dtype=dt, device=dev) + 0.5
    ys = torch.arange(h, dtype=dt, device=dev) + 0.5
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rx = ((xs - cx) / fx)[None, :].expand(h, w)
    ry = ((ys - cy) / fy)[:, None].expand(h, w)
    cam = torch.stack([rx * depth, ry * depth, depth], -1)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    return (cam - t) @ R


def depth_to_normal(depth: Tensor, viewmat: Tensor, K: Tensor) -> Tensor:
    """World-space normals of a depth map by central differences (2DGS ``depth_to_normal``).

    Args:
        depth: (H,W) view-space z.  viewmat: (4,4) world->camera.  K: (3,3).
    Returns:
        (H,W,3) n = normalize(dP/dy x dP/dx) with dP/dy = P[j+1, i] - P[j-1, i] and
        dP/dx = P[j, i+1] - P[j, i-1] (P from :func:`depth_to_points`); zero on the 1-pixel
        border (no central difference there).  With OpenCV axes this order makes n face the
        camera, the same orientation as project_surfels' flipped normals, so it can be compared
        with the rendered normal directly (2DGS uses the same order; the spec's "d_x P x d_y P"
        would point away from the camera).
    """
    pts = depth_to_points(depth, viewmat, K)
    if depth.shape[0] < 3 or depth.shape[1] < 3:
        return torch.zeros_like(pts)
    d_y = pts[2:, 1:-1] - pts[:-2, 1:-1]
    d_x = pts[1:-1, 2:] - pts[1:-1, :-2]
    n = F.normalize(torch.linalg.cross(d_y, d_x, dim=-1), dim=-1)
    return F.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def normal_consistency_from_depth(normal: Tensor, depth: Tensor, weight: Tensor, viewmat: Tensor, K: Tensor,
                                  backend: str = "auto") -> Tensor:
    """2DGS normal consistency against the depth-derived normal (stage A's L_n, METHOD.md §7).

    Args:
        normal: (H,W,3) rendered (blended) normal n.  depth: (H,W) surface depth D.
        weight: (H,W) per-pixel weight a (stage A: the detached alpha); a constant, no gradient.
        viewmat: (4,4) world->camera.  K: (3,3).
        backend: auto | cpp | torch (``dpges.kernels._build.resolve_backend``).
    Returns:
        0-dim L = mean_x (1 - n(x) . (a(x) V(D)(x))), V = :func:`depth_to_normal` (0 on the
        border), differentiable in ``normal`` and ``depth`` (and in the camera with the reference:
        a camera that requires grad goes there, as in ``project_surfels``).  The compiled kernel sums in double per
        row, so its last bits differ from the reference's.
    """
    check_tensor("depth", depth, (None, None))
    h, w = depth.shape
    check_tensor("normal", normal, (h, w, 3))
    check_tensor("weight", weight, (h, w))
    check_camera(viewmat, K, w, h)
    check_same([("normal", normal), ("depth", depth), ("weight", weight), ("viewmat", viewmat), ("K", K)])
    kind, ext = resolve_backend(backend, normal, depth, weight, viewmat, K, ext=EXT)
    weight = weight.detach()
    if kind == "cpp" and not (viewmat.requires_grad or K.requires_grad):  # no camera gradient in the kernel
        return normal_consistency_cpp(ext, normal, depth, weight, viewmat.detach(), K.detach())
    dn = depth_to_normal(depth, viewmat, K) * weight[..., None]
    return (1.0 - (normal * dn).sum(-1)).mean()
