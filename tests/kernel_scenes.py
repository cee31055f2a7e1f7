"""Tiny random scenes for kernel tests (importable by every kernel test file).

    from kernel_scenes import random_scene
    sc = random_scene(16, 16, n_surfels=4, n_gaussians=8, seed=0, dtype=torch.float64)
    out = render_dpges(sc.surfels, sc.gaussians, sc.viewmat, sc.K, sc.width, sc.height, sc.background)

Primitives are placed inside the camera frustum at depths in ``depth`` (world units), with
screen sizes given in pixels (``sigma_px``: the 1-sigma radius of a Gaussian / the unit radius
of a surfel), so a scene looks similar at 8x8 and 32x32. The camera looks at the origin from a
seeded pose that is not axis-aligned, so world->camera conventions are exercised.
Everything is generated on the CPU with a seeded ``torch.Generator`` and then moved to
``device``, so a seed gives the same scene on every device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from dpges.kernels.composite import GaussianParams, SurfelParams

__all__ = [
    "KernelScene",
    "look_at",
    "intrinsics",
    "rotmat_to_quat",
    "random_camera",
    "random_surfels",
    "random_gaussians",
    "random_scene",
]


@dataclass
class KernelScene:
    surfels: SurfelParams
    gaussians: GaussianParams
    viewmat: Tensor  # (4,4) world->camera
    K: Tensor  # (3,3)
    width: int
    height: int
    background: Tensor  # (3,)


def look_at(campos: Tensor, target: Tensor, up: Tensor) -> Tensor:
    """World->camera (4,4), OpenCV axes: +z towards ``target``, +y roughly along ``-up``."""
    z = target - campos
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z], 0)  # rows: camera axes in world coordinates
    V = torch.eye(4, dtype=campos.dtype)
    V[:3, :3] = R
    V[:3, 3] = -R @ campos
    return V


def intrinsics(width: int, height: int, fov_deg: float = 60.0, dtype=torch.float64) -> Tensor:
    """K with horizontal field of view ``fov_deg``, square pixels, principal point at the centre."""
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=dtype)


def rotmat_to_quat(R: Tensor) -> Tensor:
    """(N,3,3) rotation matrices -> (N,4) unit quaternions (w,x,y,z), w >= 0."""
    m = R
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Pick, per matrix, the numerically largest of 4w^2, 4x^2, 4y^2, 4z^2 (Shepperd).
    cand = torch.stack([1 + tr, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                        1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1)
    k = cand.argmax(-1)
    s = 2.0 * torch.sqrt(torch.clamp(cand.gather(1, k[:, None])[:, 0], min=1e-300))
    a = m
    d21, d02, d10 = a[:, 2, 1] - a[:, 1, 2], a[:, 0, 2] - a[:, 2, 0], a[:, 1, 0] - a[:, 0, 1]
    s01, s02, s12 = a[:, 0, 1] + a[:, 1, 0], a[:, 0, 2] + a[:, 2, 0], a[:, 1, 2] + a[:, 2, 1]
    q = torch.stack([
        torch.stack([s / 4, d21 / s, d02 / s, d10 / s], -1),
        torch.stack([d21 / s, s / 4, s01 / s, s02 / s], -1),
        torch.stack([d02 / s, s01 / s, s / 4, s12 / s], -1),
        torch.stack([d10 / s, s02 / s, s12 / s, s / 4], -1),
    ], 1)  # (N, 4 cases, 4)
    out = q.gather(1, k[:, None, None].expand(-1, 1, 4))[:, 0]
    return torch.where(out[:, :1] >= 0, out, -out)


def _axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """(N,3) unit axes, (N,) angles -> (N,3,3) rotations (Rodrigues)."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    Kx = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    eye = torch.eye(3, dtype=axis.dtype).expand_as(Kx)
    return eye + s * Kx + (1 - c) * (Kx @ Kx)


def random_camera(width: int, height: int, *, seed: int = 0, dtype=torch.float64, distance: float = 3.0,
                  fov_deg: float = 60.0) -> tuple[Tensor, Tensor]:
    """A seeded camera at ``distance`` from the origin looking at it: (viewmat (4,4), K (3,3))."""
    g = torch.Generator().manual_seed(seed * 7919 + 17)
    az = float(torch.rand((), generator=g, dtype=torch.float64)) * 2 * math.pi
    el = 0.2 + 0.4 * float(torch.rand((), generator=g, dtype=torch.float64))
    campos = distance * torch.tensor([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)],
                                     dtype=torch.float64)
    V = look_at(campos, torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    return V.to(dtype), intrinsics(width, height, fov_deg, torch.float64).to(dtype)


def _place(n, viewmat, K, width, height, g, depth, margin=0.1):
    """Random points inside the frustum: pixel positions in the central (1-2 margin) of the image."""
    px = (margin + (1 - 2 * margin) * torch.rand(n, generator=g, dtype=torch.float64)) * width
    py = (margin + (1 - 2 * margin) * torch.rand(n, generator=g, dtype=torch.float64)) * height
    z = depth[0] + (depth[1] - depth[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    K64, V64 = K.to(torch.float64), viewmat.to(torch.float64)
    X = torch.stack([(px - K64[0, 2]) * z / K64[0, 0], (py - K64[1, 2]) * z / K64[1, 1], z], -1)
    R, t = V64[:3, :3], V64[:3, 3]
    return (X - t) @ R, z  # camera -> world: R^T (X - t)


def _sh(n, g, sh_degree, rest_scale=0.15):
    c = (sh_degree + 1) ** 2
    sh = torch.zeros(n, c, 3, dtype=torch.float64)
    rgb = 0.15 + 0.7 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    sh[:, 0] = (rgb - 0.5) / 0.28209479177387814
    if c > 1:
        sh[:, 1:] = rest_scale * torch.randn(n, c - 1, 3, generator=g, dtype=torch.float64)
    return sh


def _sb(n, g, lobes):
    if lobes == 0:
        return None
    sb = torch.zeros(n, lobes, 6, dtype=torch.float64)
    sb[..., 0:3] = 0.3 * torch.randn(n, lobes, 3, generator=g, dtype=torch.float64)
    sb[..., 3] = math.pi * torch.rand(n, lobes, generator=g, dtype=torch.float64)
    sb[..., 4] = 2 * math.pi * torch.rand(n, lobes, generator=g, dtype=torch.float64)
    sb[..., 5] = 0.3 * torch.randn(n, lobes, generator=g, dtype=torch.float64)
    return sb


def random_surfels(n: int, viewmat: Tensor, K: Tensor, width: int, height: int, *, seed: int = 0,
                   dtype=torch.float64, device="cpu", depth=(2.0, 4.0), sigma_px=(1.0, 2.5),
                   max_tilt_deg: float = 50.0, sh_degree: int = 0, sb_lobes: int = 0,
                   eps: float = 0.02) -> SurfelParams:
    """``n`` surfels in the frustum, tilted at most ``max_tilt_deg`` from facing the camera.

    ``sigma_px``: range of the projected unit radius (s * fx / z) in pixels; the visible disc
    (G >= 1/255) is ~3.33x that.
    """
    g = torch.Generator().manual_seed(seed * 1000003 + 1)
    means, z = _place(n, viewmat, K, width, height, g, depth)
    f = float(K[0, 0])
    sig = sigma_px[0] + (sigma_px[1] - sigma_px[0]) * torch.rand(n, 2, generator=g, dtype=torch.float64)
    scales = sig * z[:, None] / f
    # Orientation: camera-facing frame, tilted about a random in-plane axis, spun about the normal.
    spin = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    tilt = math.radians(max_tilt_deg) * torch.rand(n, generator=g, dtype=torch.float64)
    ax_ang = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    axis = torch.stack([torch.cos(ax_ang), torch.sin(ax_ang), torch.zeros_like(ax_ang)], -1)
    z_axis = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(n, 3)
    R_cam = _axis_angle(axis, tilt) @ _axis_angle(z_axis, spin)
    R_world = viewmat.to(torch.float64)[:3, :3].T @ R_cam
    quats = rotmat_to_quat(R_world)
    # A raw (unnormalised) quaternion exercises the normalisation.
    quats = quats * (0.5 + torch.rand(n, 1, generator=g, dtype=torch.float64))
    sp = SurfelParams(means=means, quats=quats, scales=scales, sh=_sh(n, g, sh_degree),
                      eps=torch.full((n,), float(eps), dtype=torch.float64), sb=_sb(n, g, sb_lobes))
    return _to(sp, dtype, device)


def random_gaussians(m: int, viewmat: Tensor, K: Tensor, width: int, height: int, *, seed: int = 0,
                     dtype=torch.float64, device="cpu", depth=(1.5, 4.5), sigma_px=(0.6, 2.0),
                     opacity=(0.3, 0.9), sh_degree: int = 0, sb_lobes: int = 0) -> GaussianParams:
    """``m`` random anisotropic Gaussians in the frustum; ``sigma_px`` = projected scale range."""
    g = torch.Generator().manual_seed(seed * 1000003 + 2)
    means, z = _place(m, viewmat, K, width, height, g, depth)
    f = float(K[0, 0])
    sig = sigma_px[0] + (sigma_px[1] - sigma_px[0]) * torch.rand(m, 3, generator=g, dtype=torch.float64)
    scales = sig * z[:, None] / f
    quats = torch.randn(m, 4, generator=g, dtype=torch.float64)
    op = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(m, generator=g, dtype=torch.float64)
    gp = GaussianParams(means=means, quats=quats, scales=scales, opacities=op, sh=_sh(m, g, sh_degree),
                        sb=_sb(m, g, sb_lobes))
    return _to(gp, dtype, device)


def _to(p, dtype, device):
    for k, v in vars(p).items():
        if isinstance(v, Tensor):
            setattr(p, k, v.to(device=device, dtype=dtype))
    return p


def random_scene(width: int = 16, height: int = 16, n_surfels: int = 4, n_gaussians: int = 8, *, seed: int = 0,
                 dtype=torch.float64, device="cpu", sh_degree: int = 0, sb_lobes: int = 0,
                 background=(0.2, 0.3, 0.4), **kw) -> KernelScene:
    """Camera + surfels + Gaussians; extra ``kw`` keys prefixed ``s_`` / ``g_`` go to the builders,
    e.g. ``s_sigma_px=(2, 4)``, ``g_opacity=(0.5, 0.6)``."""
    V, K = random_camera(width, height, seed=seed, dtype=torch.float64)
    skw = {k[2:]: v for k, v in kw.items() if k.startswith("s_")}
    gkw = {k[2:]: v for k, v in kw.items() if k.startswith("g_")}
    bad = [k for k in kw if not k.startswith(("s_", "g_"))]
    if bad:
        raise TypeError(f"unknown options {bad}")
    s = random_surfels(n_surfels, V, K, width, height, seed=seed, dtype=dtype, device=device,
                       sh_degree=sh_degree, sb_lobes=sb_lobes, **skw)
    gs = random_gaussians(n_gaussians, V, K, width, height, seed=seed, dtype=dtype, device=device,
                          sh_degree=sh_degree, sb_lobes=sb_lobes, **gkw)
    return KernelScene(surfels=s, gaussians=gs, viewmat=V.to(device=device, dtype=dtype),
                       K=K.to(device=device, dtype=dtype), width=width, height=height,
                       background=torch.tensor(background, dtype=dtype, device=device))


# --- distances from the discontinuities of the model (for finite-difference gradient checks) ---
#
# A gradient check is only meaningful where the rendered function is smooth in a neighbourhood of
# the inputs. The model's discontinuities are the surfel support G = 1/255, the clamp gate
# w G = 1, depth ties between fragments of one pixel, the Gaussian alpha cut 1/255 and the
# Gaussian-depth-vs-layer-depth tests. These helpers measure how far a scene is from each one;
# tests assert the margins exceed a band instead of loosening tolerances.


def surfel_margins(sp, width: int, height: int, w: float = 30.0, near: float = 0.2) -> dict:
    """min over (surfel, pixel) pairs of |ln(255 G)| (support), |ln(w G)| (clamp gate), and the
    smallest depth gap between two fragments of one pixel. ``sp``: a SurfelProjection."""
    from dpges.kernels.peel import MIN_G, box_pixel_pairs, pixel_centres, ray_splat

    prim, pix = box_pixel_pairs(sp.means2d, sp.radii[:, 0], sp.radii[:, 1], sp.valid, width, height)
    x, y = pixel_centres(pix, width, sp.transmats.dtype)
    _, _, z, G, p2 = ray_splat(sp.transmats.detach()[prim], x, y)
    ok = (p2 != 0) & (z >= near)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    g = torch.where(ok, (G / MIN_G).log().abs(), inf)
    keep = ok & (G >= MIN_G)
    wg = (w * G[keep]).log().abs()
    pz, ppix = z[keep], pix[keep]
    o = torch.argsort(pz, stable=True)
    pz, ppix = pz[o], ppix[o]
    o = torch.argsort(ppix, stable=True)
    pz, ppix = pz[o], ppix[o]
    gaps = (pz[1:] - pz[:-1])[ppix[1:] == ppix[:-1]]
    near_gap = (z[keep] - near).abs()
    mn = lambda t: float(t.min()) if t.numel() else float("inf")  # noqa: E731
    return dict(support=mn(g), gate=mn(wg), depth_gap=min(mn(gaps), mn(near_gap)))


def splat_margins(gp, peel, width: int, height: int) -> dict:
    """min over (Gaussian, pixel) pairs of |ln(255 alpha)| and of |d_i - D~_j| over all finite
    layer thresholds (which include d_cull). ``gp``: GaussianProjection, ``peel``: PeelOutput."""
    from dpges.kernels.peel import MIN_G, box_pixel_pairs, pixel_centres

    prim, pix = box_pixel_pairs(gp.means2d, gp.radii, gp.radii, gp.valid, width, height)
    x, y = pixel_centres(pix, width, gp.means2d.dtype)
    dx, dy = x - gp.means2d.detach()[prim, 0], y - gp.means2d.detach()[prim, 1]
    c = gp.conics.detach()[prim]
    al = gp.opacities.detach()[prim] * torch.exp(-0.5 * (c[:, 0] * dx * dx + 2 * c[:, 1] * dx * dy + c[:, 2] * dy * dy))
    a_m = (al / MIN_G).log().abs()
    Kl = peel.depths_adj.shape[-1]
    hit = al >= MIN_G  # the depth tests matter only for pairs that pass the alpha cut
    dadj = peel.depths_adj.reshape(-1, Kl)[pix[hit]]
    dd = (gp.depths.detach()[prim[hit], None] - dadj).abs()
    dd = dd[torch.isfinite(dd)]
    mn = lambda t: float(t.min()) if t.numel() else float("inf")  # noqa: E731
    return dict(alpha=mn(a_m), depth=mn(dd))
