"""Projection of surfels (2DGS ray-splat transforms) and 3D Gaussians (EWA) into a camera.

``project_surfels`` / ``project_gaussians`` validate their inputs and dispatch on ``backend``
(``"auto"|"cpp"|"torch"``, see :func:`dpges.kernels._build.resolve_backend`):

* the reference, ``_project_surfels_reference`` / ``_project_gaussians_reference``: pure PyTorch,
  device-agnostic, differentiable by autograd w.r.t. every tensor input (viewmat and K included);
* the compiled kernel (``_projection_cpp.py``, ``csrc/projection_math.h``, extension
  ``dpges_projection``): C++17/OpenMP with a hand-written backward, gradients w.r.t. the
  primitive parameters only.  It runs when the backend resolves to ``cpp`` *and* neither
  ``viewmat`` nor ``K`` requires grad; otherwise the reference runs (also for ``backend="cpp"``,
  since the compiled op has no camera gradient).  Both give the same radii and valid flags and
  agree to rounding on everything else (tests/test_projection_cpp.py).

Conventions (docs/METHOD.md §14.1, kernels contract): ``viewmat`` (4,4) is world->camera with OpenCV axes
(+z forward); ``K`` (3,3) maps camera points to continuous pixel coordinates
x = fx*X/Z + cx, y = fy*Y/Z + cy; pixel (i, j) has its centre at (i + 0.5, j + 0.5).

Every output entry is finite: entries of invalid primitives (behind the near plane, degenerate,
overflowed) are replaced by zeros and flagged ``valid = False``, so the downstream ops can
reject NaN/inf inputs strictly.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from ._build import resolve_backend
from .constants import CUTOFF, FRUSTUM_CLAMP, MIP_FILTER, NEAR
from ._projection_cpp import EXT, project_gaussians_cpp, project_surfels_cpp
from .validate import check_camera, check_count, check_positive, check_same, check_tensor

__all__ = [
    "SurfelProjection",
    "GaussianProjection",
    "quat_to_rotmat",
    "camera_position",
    "project_surfels",
    "project_gaussians",
]


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices from raw quaternions.

    Args:
        quats: (N,4) raw (w, x, y, z), real part first; normalised here (METHOD.md §2.1).
    Returns:
        (N,3,3) R with the usual unit-quaternion formula, e.g. R[0,0] = 1 - 2(y^2 + z^2).
    """
    q = F.normalize(quats, dim=-1)
    w, x, y, z = q.unbind(-1)
    r00 = 1 - 2 * (y * y + z * z)
    r01 = 2 * (x * y - w * z)
    r02 = 2 * (x * z + w * y)
    r10 = 2 * (x * y + w * z)
    r11 = 1 - 2 * (x * x + z * z)
    r12 = 2 * (y * z - w * x)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return torch.stack([r00, r01, r02, r10, r11, r12, r20, r21, r22], dim=-1).reshape(q.shape[:-1] + (3, 3))


def camera_position(viewmat: Tensor) -> Tensor:
    """World-space camera centre c = -R^T t of a world->camera matrix (4,4) -> (3,)."""
    R = viewmat[:3, :3]
    return -(R.transpose(0, 1) @ viewmat[:3, 3])


def _box_hits_image(means2d: Tensor, rx: Tensor, ry: Tensor, width: int, height: int) -> Tensor:
    """The box means2d +- (rx, ry) overlaps the image rectangle [0, W] x [0, H]."""
    x, y = means2d[:, 0], means2d[:, 1]
    return (x + rx >= 0) & (x - rx <= width) & (y + ry >= 0) & (y - ry <= height)


@dataclass
class SurfelProjection:
    """Per-surfel screen-space quantities (N surfels)."""

    transmats: Tensor
    """(N,3,3) M = K @ [R t_u | R t_v | R p + t]: local (u,v,1) -> (x*z, y*z, z); rows T_u, T_v, T_w."""
    depths: Tensor
    """(N,) view-space z of the centre."""
    means2d: Tensor
    """(N,2) projected centre in pixels (0 for surfels at or behind the near plane)."""
    radii: Tensor
    """(N,2) half-extents (px) of a conservative AABB around means2d holding the disc at ``cutoff``;
    0 for invalid surfels; no grad."""
    normals: Tensor
    """(N,3) world-space unit normal R[:,2], flipped to face the camera (double-sided, spec A19)."""
    valid: Tensor
    """(N,) bool: depth > near, finite, AABB intersects the image."""


def project_surfels(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    near: float = NEAR,
    cutoff: float = CUTOFF,
    backend: str = "auto",
) -> SurfelProjection:
    """Project surfels (2D discs) into a camera (METHOD.md §2.1).

    Args:
        means: (N,3) centres p.
        quats: (N,4) raw quaternions (w,x,y,z).
        scales: (N,2) activated scales (s_u, s_v).
        viewmat: (4,4) world->camera.  K: (3,3) intrinsics.  width, height: image size.
        near: near plane on the centre depth.
        cutoff: local radius (scaled units) the screen box must contain (GES: 3.4 > sqrt(2 ln 255)).
        backend: auto | cpp | torch (module doc: the compiled kernel needs viewmat, K without grad).
    Returns:
        :class:`SurfelProjection`.

    The box is the exact bounding box of the projected disc u^2 + v^2 <= cutoff^2, from the dual
    conic C* = M diag(1, 1, -1/cutoff^2) M^T: the vertical tangents x0 solve
    C*_00 - 2 x0 C*_02 + x0^2 C*_22 = 0. It is a bounded ellipse iff C*_22 < 0 (the whole disc
    is in front of the camera); otherwise the projection is unbounded and the box covers the
    whole image (conservative; fragments behind ``near`` are dropped per pixel).
    """
    check_tensor("means", means, (None, 3))
    n = means.shape[0]
    check_tensor("quats", quats, (None, 4))
    check_tensor("scales", scales, (None, 2))
    check_count("quats", quats, n, "surfels")
    check_count("scales", scales, n, "surfels")
    width, height = check_camera(viewmat, K, width, height)
    check_same([("means", means), ("quats", quats), ("scales", scales), ("viewmat", viewmat), ("K", K)])
    near = check_positive("near", near, allow_zero=True)
    cutoff = check_positive("cutoff", cutoff)
    kind, ext = resolve_backend(backend, means, quats, scales, viewmat, K, ext=EXT)
    if kind == "cpp" and not (viewmat.requires_grad or K.requires_grad):
        M, depths, m2, radii, normals, valid = project_surfels_cpp(ext, means, quats, scales, viewmat, K, width,
                                                                   height, near, cutoff)
        return SurfelProjection(transmats=M, depths=depths, means2d=m2, radii=radii, normals=normals, valid=valid)
    return _project_surfels_reference(means, quats, scales, viewmat, K, width, height, near, cutoff)


def _project_surfels_reference(
    means: Tensor, quats: Tensor, scales: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int, near: float,
    cutoff: float,
) -> SurfelProjection:
    """The PyTorch reference of :func:`project_surfels` (inputs already validated)."""
    R = quat_to_rotmat(quats)
    Rc, tc = viewmat[:3, :3], viewmat[:3, 3]
    t_u = (R[:, :, 0] * scales[:, 0:1]) @ Rc.T
    t_v = (R[:, :, 1] * scales[:, 1:2]) @ Rc.T
    p_c = means @ Rc.T + tc
    cols = torch.stack([t_u, t_v, p_c], dim=-1)  # (N,3,3), columns t_u, t_v, p in camera space
    M = K @ cols
    depths = p_c[:, 2]

    front = depths > near
    z_safe = torch.where(front, depths, torch.ones_like(depths))
    means2d = torch.stack([M[:, 0, 2] / z_safe, M[:, 1, 2] / z_safe], dim=-1)

    # Double-sided surfels: flip n so that n . (p - campos) <= 0 (faces the camera), spec A19.
    nrm = R[:, :, 2]
    campos = camera_position(viewmat)
    facing = ((means - campos) * nrm).sum(-1)
    normals = torch.where((facing > 0)[:, None], -nrm, nrm)

    with torch.no_grad():
        Md = M.detach()
        Tu, Tv, Tw = Md[:, 0], Md[:, 1], Md[:, 2]
        qd = Md.new_tensor([1.0, 1.0, -1.0 / (cutoff * cutoff)])
        c22 = (Tw * Tw * qd).sum(-1)
        c02 = (Tu * Tw * qd).sum(-1)
        c12 = (Tv * Tw * qd).sum(-1)
        c00 = (Tu * Tu * qd).sum(-1)
        c11 = (Tv * Tv * qd).sum(-1)
        bounded = c22 < 0
        c22s = torch.where(bounded, c22, -torch.ones_like(c22))
        xc, yc = c02 / c22s, c12 / c22s
        hx = torch.sqrt(torch.clamp(xc * xc - c00 / c22s, min=0.0))
        hy = torch.sqrt(torch.clamp(yc * yc - c11 / c22s, min=0.0))
        m2 = means2d.detach()
        rx = (xc - m2[:, 0]).abs() + hx
        ry = (yc - m2[:, 1]).abs() + hy
        # Unbounded projection: a box around means2d that covers the whole image.
        rx_all = torch.maximum(m2[:, 0].abs(), (width - m2[:, 0]).abs()) + 1.0
        ry_all = torch.maximum(m2[:, 1].abs(), (height - m2[:, 1]).abs()) + 1.0
        rx = torch.where(bounded, rx, rx_all)
        ry = torch.where(bounded, ry, ry_all)
        finite = (
            torch.isfinite(Md).flatten(1).all(-1)
            & torch.isfinite(m2).all(-1)
            & torch.isfinite(rx)
            & torch.isfinite(ry)
            & torch.isfinite(normals.detach()).all(-1)
        )
        valid = front & finite
        valid = valid & _box_hits_image(torch.where(valid[:, None], m2, 0.0), rx, ry, width, height)
        radii = torch.where(valid[:, None], torch.stack([rx, ry], -1), torch.zeros_like(m2))

    zero = torch.zeros((), dtype=M.dtype, device=M.device)
    return SurfelProjection(
        transmats=torch.where(valid[:, None, None], M, zero),
        depths=torch.where(valid, depths, zero),
        means2d=torch.where(valid[:, None], means2d, zero),
        radii=radii,
        normals=torch.where(valid[:, None], normals, zero),
        valid=valid,
    )


@dataclass
class GaussianProjection:
    """Per-Gaussian screen-space quantities (M Gaussians)."""

    means2d: Tensor
    """(M,2) projected centre in pixels."""
    conics: Tensor
    """(M,3) (a,b,c) of inv(Sigma2D + mip*I); power = -0.5 (a dx^2 + 2 b dx dy + c dy^2), d = pixel - mean2d."""
    opacities: Tensor
    """(M,) effective opacity sigma * coef (coef = 1 without mip)."""
    depths: Tensor
    """(M,) view-space z of the centre."""
    radii: Tensor
    """(M,) float ceil(cutoff * sqrt(lambda_max)) in pixels, 0 if invalid; no grad."""
    valid: Tensor
    """(M,) bool: depth > near, det > 0, finite, box intersects the image."""


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    near: float = NEAR,
    mip: float | None = MIP_FILTER,
    cutoff: float = CUTOFF,
    clamp: float = FRUSTUM_CLAMP,
    backend: str = "auto",
) -> GaussianProjection:
    """EWA projection of 3D Gaussians with the GES/Mip-Splatting 2D filter (METHOD.md §2.2).

    Args:
        means: (M,3).  quats: (M,4) raw (w,x,y,z).  scales: (M,3) activated.
        opacities: (M,) activated peak opacity sigma.
        viewmat, K, width, height: camera (see module doc).
        near: near plane on the centre depth.
        mip: 2D filter variance added to Sigma2D (GES ``kernel_size = 0.1``); None = no filter.
        cutoff: radius in standard deviations of the screen box (3.4 as GES).
        clamp: J is evaluated with x/z, y/z clamped to +-clamp*tan(fov/2), tan(fovx/2) = W/(2 fx).
        backend: auto | cpp | torch (module doc: the compiled kernel needs viewmat, K without grad).
    Returns:
        :class:`GaussianProjection`.

    Formulas: Sigma = R S S^T R^T; J = [[fx/z, 0, -fx x'/z^2], [0, fy/z, -fy y'/z^2]] with the
    clamped x', y'; Sigma2D = J Rc Sigma Rc^T J^T; det0 = det Sigma2D; Sigma2D += mip I;
    det1 = det Sigma2D; coef = sqrt(max(det0/(det1 + 1e-6), 0) + 1e-6) (the max(.,0) only guards
    round-off for near-singular Sigma2D); opacity = sigma * coef; radius =
    ceil(cutoff * sqrt(lambda_max)) with the exact larger eigenvalue of Sigma2D.
    """
    check_tensor("means", means, (None, 3))
    m = means.shape[0]
    check_tensor("quats", quats, (None, 4))
    check_tensor("scales", scales, (None, 3))
    check_tensor("opacities", opacities, (None,))
    for nm, t in (("quats", quats), ("scales", scales), ("opacities", opacities)):
        check_count(nm, t, m, "Gaussians")
    width, height = check_camera(viewmat, K, width, height)
    check_same(
        [("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities),
         ("viewmat", viewmat), ("K", K)]
    )
    near = check_positive("near", near, allow_zero=True)
    cutoff = check_positive("cutoff", cutoff)
    clamp = check_positive("clamp", clamp)
    if mip is not None:
        mip = check_positive("mip", mip, allow_zero=True)
    kind, ext = resolve_backend(backend, means, quats, scales, opacities, viewmat, K, ext=EXT)
    if kind == "cpp" and not (viewmat.requires_grad or K.requires_grad):
        m2, conics, opac, depths, radii, valid = project_gaussians_cpp(ext, means, quats, scales, opacities, viewmat,
                                                                       K, width, height, near, mip, cutoff, clamp)
        return GaussianProjection(means2d=m2, conics=conics, opacities=opac, depths=depths, radii=radii, valid=valid)
    return _project_gaussians_reference(means, quats, scales, opacities, viewmat, K, width, height, near, mip, cutoff,
                                        clamp)


def _project_gaussians_reference(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmat: Tensor, K: Tensor, width: int,
    height: int, near: float, mip: float | None, cutoff: float, clamp: float,
) -> GaussianProjection:
    """The PyTorch reference of :func:`project_gaussians` (inputs already validated)."""
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2], K[1, 2]
    R = quat_to_rotmat(quats)
    S = R * scales[:, None, :]  # R diag(s)
    Sigma = S @ S.transpose(1, 2)
    Rc, tc = viewmat[:3, :3], viewmat[:3, 3]
    p_c = means @ Rc.T + tc
    z = p_c[:, 2]
    front = z > near
    zs = torch.where(front, z, torch.ones_like(z))

    lim_x = clamp * width / (2.0 * float(fx))
    lim_y = clamp * height / (2.0 * float(fy))
    tx = torch.clamp(p_c[:, 0] / zs, -lim_x, lim_x) * zs
    ty = torch.clamp(p_c[:, 1] / zs, -lim_y, lim_y) * zs
    zero = torch.zeros_like(zs)
    J = torch.stack(
        [
            torch.stack([fx / zs, zero, -fx * tx / (zs * zs)], -1),
            torch.stack([zero, fy / zs, -fy * ty / (zs * zs)], -1),
        ],
        dim=1,
    )  # (M,2,3)
    T = J @ Rc
    cov = T @ Sigma @ T.transpose(1, 2)
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det0 = a * c - b * b
    if mip is not None:
        a = a + mip
        c = c + mip
        det1 = a * c - b * b
        coef = torch.sqrt(torch.clamp(det0 / (det1 + 1e-6), min=0.0) + 1e-6)
    else:
        det1 = det0
        coef = torch.ones_like(det0)
    det_ok = det1 > 0
    dets = torch.where(det_ok, det1, torch.ones_like(det1))
    conics = torch.stack([c / dets, -b / dets, a / dets], dim=-1)
    means2d = torch.stack([fx * p_c[:, 0] / zs + cx, fy * p_c[:, 1] / zs + cy], dim=-1)
    opac = opacities * coef

    with torch.no_grad():
        ad, cd, d1 = a.detach(), c.detach(), det1.detach()
        mid = 0.5 * (ad + cd)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - d1, min=0.0))
        r = torch.ceil(cutoff * torch.sqrt(torch.clamp(lam, min=0.0)))
        finite = (
            torch.isfinite(conics.detach()).all(-1)
            & torch.isfinite(means2d.detach()).all(-1)
            & torch.isfinite(opac.detach())
            & torch.isfinite(r)
        )
        valid = front & det_ok & finite
        m2 = torch.where(valid[:, None], means2d.detach(), 0.0)
        r = torch.where(valid, r, torch.zeros_like(r))
        valid = valid & _box_hits_image(m2, r, r, width, height)
        radii = torch.where(valid, r, torch.zeros_like(r))

    zt = torch.zeros((), dtype=means.dtype, device=means.device)
    return GaussianProjection(
        means2d=torch.where(valid[:, None], means2d, zt),
        conics=torch.where(valid[:, None], conics, zt),
        opacities=torch.where(valid, opac, zt),
        depths=torch.where(valid, z, zt),
        radii=radii,
        valid=valid,
    )


def screen_primitives(size: int, n: int, seed: int, sigma_px: tuple[float, float], scale_dims: int):
    """Shared set-up of the rasterizers' ``benchmark_case`` scenes (float64).

    A 60-degree pinhole camera at the origin looking down +z (size x size pixels) and ``n``
    primitive centres at uniformly random pixels with depths in [2, 6], with per-axis scales whose
    projection is uniform in ``sigma_px`` pixels.  Returns ``(K, viewmat, means, scales, g)``;
    ``g`` is the generator, so callers draw their remaining attributes from the same sequence.
    """
    g = torch.Generator().manual_seed(seed)
    f = 0.5 * size / math.tan(math.radians(30.0))
    K = torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    V = torch.eye(4, dtype=torch.float64)
    z = 2.0 + 4.0 * torch.rand(n, generator=g, dtype=torch.float64)
    px = torch.rand(n, 2, generator=g, dtype=torch.float64) * size
    means = torch.stack([(px[:, 0] - size / 2) * z / f, (px[:, 1] - size / 2) * z / f, z], -1)
    sig = sigma_px[0] + (sigma_px[1] - sigma_px[0]) * torch.rand(n, scale_dims, generator=g, dtype=torch.float64)
    scales = sig * z[:, None] / f
    return K, V, means, scales, g
