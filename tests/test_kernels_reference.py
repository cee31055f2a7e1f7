"""The PyTorch reference of the DP-GES renderer: geometry, gradients, and a brute-force oracle.

Gradient checks run in float64 on tiny scenes that are asserted to lie away from every
discontinuity of the model (support edge, clamp gate, depth ties, alpha cut, depth tests), so
the finite differences see a smooth function and the tolerances stay at gradcheck's defaults.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

import kernel_bruteforce as bf
from kernel_scenes import random_scene, splat_margins, surfel_margins
from dpges.kernels.colour import eval_sh, rgb_to_sh, sb_colour, sh_colour, view_dirs
from dpges.kernels.composite import GaussianParams, RenderOptions, SurfelParams, composite, render_dpges
from dpges.kernels.peel import ray_splat, surfel_peel
from dpges.kernels.projection import camera_position, project_gaussians, project_surfels, quat_to_rotmat
from dpges.kernels.splat import gaussian_splat

F64 = torch.float64
#: Minimum distance (log-ratio for G / alpha, world units for depths) from a discontinuity.
BAND = 1e-3


def _proj_s(sc):
    s = sc.surfels
    return project_surfels(s.means, s.quats, s.scales, sc.viewmat, sc.K, sc.width, sc.height)


def _proj_g(sc, mip=0.1):
    g = sc.gaussians
    return project_gaussians(g.means, g.quats, g.scales, g.opacities, sc.viewmat, sc.K, sc.width, sc.height, mip=mip)


def _assert_surfel_band(sp, W, H, w=30.0):
    m = surfel_margins(sp, W, H, w=w)
    assert m["support"] > BAND and m["gate"] > BAND and m["depth_gap"] > BAND, m


# ----------------------------------------------------------------------------------------------
# projection


def test_quat_to_rotmat_is_the_normalised_rotation():
    q = torch.randn(20, 4, dtype=F64, generator=torch.Generator().manual_seed(3))
    R = quat_to_rotmat(q)
    eye = torch.eye(3, dtype=F64).expand(20, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(20, dtype=F64), atol=1e-12)
    for i in range(20):
        assert np.allclose(R[i].numpy(), bf.np_quat_to_R(q[i].numpy()), atol=1e-12)
    # A rotation by angle a about +z: q = (cos a/2, 0, 0, sin a/2), scaled (raw) by 3.
    a = 0.7
    Rz = quat_to_rotmat(3 * torch.tensor([[math.cos(a / 2), 0, 0, math.sin(a / 2)]], dtype=F64))[0]
    exp = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=F64)
    assert torch.allclose(Rz, exp, atol=1e-12)


def test_transmats_map_local_points_to_pixels_and_ray_splat_inverts_them():
    sc = random_scene(16, 12, n_surfels=6, n_gaussians=0, seed=2)
    s, sp = sc.surfels, _proj_s(sc)
    assert sp.valid.all()
    R = quat_to_rotmat(s.quats)
    g = torch.Generator().manual_seed(0)
    uv = torch.randn(6, 2, dtype=F64, generator=g)
    P = s.means + uv[:, :1] * s.scales[:, :1] * R[:, :, 0] + uv[:, 1:] * s.scales[:, 1:] * R[:, :, 1]
    Pc = P @ sc.viewmat[:3, :3].T + sc.viewmat[:3, 3]
    pix = Pc @ sc.K.T
    xy = pix[:, :2] / pix[:, 2:]
    hom = sp.transmats @ torch.cat([uv, torch.ones(6, 1, dtype=F64)], 1)[..., None]
    assert torch.allclose(hom[:, :, 0], torch.cat([xy * Pc[:, 2:], Pc[:, 2:]], 1), atol=1e-10)
    u, v, z, G, p2 = ray_splat(sp.transmats, xy[:, 0], xy[:, 1])
    assert (p2 != 0).all()
    assert torch.allclose(torch.stack([u, v], 1), uv, atol=1e-9)
    assert torch.allclose(z, Pc[:, 2], atol=1e-10)
    assert torch.allclose(G, torch.exp(-0.5 * (uv**2).sum(1)), atol=1e-12)
    centre = torch.stack([s.means @ sc.viewmat[:3, :3].T + sc.viewmat[:3, 3]], 0)[0]
    assert torch.allclose(sp.depths, centre[:, 2], atol=1e-12)


def test_surfel_boxes_contain_the_disc_at_cutoff():
    sc = random_scene(24, 24, n_surfels=12, n_gaussians=0, seed=5, s_max_tilt_deg=80.0)
    s = sc.surfels
    # One extra surfel whose disc crosses the camera plane: huge and seen edge-on-ish.
    means = torch.cat([s.means, s.means[:1]])
    quats = torch.cat([s.quats, torch.tensor([[0.3, 0.9, 0.1, 0.2]], dtype=F64)])
    scales = torch.cat([s.scales, torch.tensor([[5.0, 5.0]], dtype=F64)])
    sp = project_surfels(means, quats, scales, sc.viewmat, sc.K, 24, 24)
    R = quat_to_rotmat(quats)
    th = torch.linspace(0, 2 * math.pi, 2001, dtype=F64)
    for n in range(means.shape[0]):
        if not sp.valid[n]:
            continue
        ring = ((3.4 * torch.cos(th))[:, None] * scales[n, 0] * R[n, :, 0]
                + (3.4 * torch.sin(th))[:, None] * scales[n, 1] * R[n, :, 1])
        P = (means[n] + ring) @ sc.viewmat[:3, :3].T + sc.viewmat[:3, 3]
        if (P[:, 2] <= 0).any():
            # unbounded projection: the box must cover the whole image
            lo, hi = sp.means2d[n] - sp.radii[n], sp.means2d[n] + sp.radii[n]
            assert lo[0] <= 0 and lo[1] <= 0 and hi[0] >= 24 and hi[1] >= 24
            continue
        xy = (P @ sc.K.T)[:, :2] / P[:, 2:]
        assert ((xy - sp.means2d[n]).abs() <= sp.radii[n] + 1e-9).all()
        # ... and is tight: the extreme ring points touch it on one side per axis
        ext = (xy - sp.means2d[n]).abs().max(0).values
        assert torch.allclose(ext, sp.radii[n], rtol=1e-4)
    assert sp.valid[-1]


def test_surfel_normals_face_the_camera_and_invalid_surfels_are_zeroed():
    sc = random_scene(16, 16, n_surfels=8, n_gaussians=0, seed=1, s_max_tilt_deg=85.0)
    s = sc.surfels
    flip = torch.tensor([1, -1, 1, -1, 1, -1, 1, -1], dtype=F64)[:, None]
    # q -> rotation by pi about the local x axis flips R[:,2] (q * (0,1,0,0)).
    w, x, y, z = s.quats.unbind(-1)
    qflip = torch.stack([-x, w, z, -y], -1)
    quats = torch.where(flip > 0, s.quats, qflip)
    sp = project_surfels(s.means, quats, s.scales, sc.viewmat, sc.K, 16, 16)
    campos = camera_position(sc.viewmat)
    assert ((sp.normals * (s.means - campos)).sum(-1) <= 0).all()
    assert torch.allclose(sp.normals.norm(dim=-1), torch.ones(8, dtype=F64))
    sp0 = _proj_s(sc)
    assert torch.allclose(sp.normals, sp0.normals, atol=1e-12)  # double-sided: same facing normal
    behind = project_surfels(2 * campos - s.means, s.quats, s.scales, sc.viewmat, sc.K, 16, 16)
    assert not behind.valid.any()
    assert (behind.radii == 0).all() and (behind.transmats == 0).all()


@pytest.mark.parametrize("mip", [0.1, None])
def test_project_gaussians_matches_bruteforce(mip):
    sc = random_scene(16, 12, n_surfels=0, n_gaussians=10, seed=4)
    g = sc.gaussians
    # one Gaussian far off-axis so the Jacobian clamp is active
    means = g.means.clone()
    means[0] = means[0] + 5.0 * sc.viewmat[0, :3]
    gp = project_gaussians(means, g.quats, g.scales, g.opacities, sc.viewmat, sc.K, 16, 12, mip=mip)
    ref = bf.gaussian_footprints(means.numpy(), g.quats.numpy(), g.scales.numpy(), g.opacities.numpy(),
                                 sc.viewmat.numpy(), sc.K.numpy(), 16, 12, mip=mip)
    for n in range(10):
        if ref[n] is None:
            assert not gp.valid[n]
            continue
        m2, conic, op, dep, rad = ref[n]
        if not gp.valid[n]:  # the box misses the image: allowed only then
            assert abs(m2[0] - 8) > rad + 8 or abs(m2[1] - 6) > rad + 6
            continue
        assert np.allclose(gp.means2d[n].numpy(), m2, atol=1e-10)
        assert np.allclose(gp.conics[n].numpy(), [conic[0, 0], conic[0, 1], conic[1, 1]], rtol=1e-9)
        assert abs(float(gp.opacities[n]) - op) < 1e-12
        assert abs(float(gp.depths[n]) - dep) < 1e-12
        assert float(gp.radii[n]) == rad
    if mip is None:
        assert torch.allclose(gp.opacities[gp.valid], g.opacities[gp.valid])
    else:
        assert (gp.opacities[gp.valid] < g.opacities[gp.valid]).all()


def test_gradcheck_project_surfels():
    sc = random_scene(16, 16, n_surfels=3, n_gaussians=0, seed=0)
    s = sc.surfels
    args = [t.clone().requires_grad_(True) for t in (s.means, s.quats, s.scales)]

    def fn(m, q, sc_):
        p = project_surfels(m, q, sc_, sc.viewmat, sc.K, 16, 16)
        return p.transmats, p.means2d, p.normals, p.depths

    assert gradcheck(fn, args)


@pytest.mark.parametrize("mip", [0.1, None])
def test_gradcheck_project_gaussians(mip):
    sc = random_scene(16, 16, n_surfels=0, n_gaussians=4, seed=0)
    g = sc.gaussians
    means = g.means.clone()
    means[0] = means[0] + 5.0 * sc.viewmat[0, :3]  # clamped Jacobian
    gp = project_gaussians(means, g.quats, g.scales, g.opacities, sc.viewmat, sc.K, 16, 16, mip=mip)
    x_over_z = (means @ sc.viewmat[:3, :3].T + sc.viewmat[:3, 3])[:, 0] / gp.depths
    lim = 1.3 * 16 / (2 * float(sc.K[0, 0]))
    assert abs(float(x_over_z[0])) > lim + BAND and (x_over_z[1:].abs() < lim - BAND).all()
    args = [t.clone().requires_grad_(True) for t in (means, g.quats, g.scales, g.opacities)]

    def fn(m, q, s_, o):
        p = project_gaussians(m, q, s_, o, sc.viewmat, sc.K, 16, 16, mip=mip)
        return p.means2d, p.conics, p.opacities, p.depths

    assert gradcheck(fn, args)


# ----------------------------------------------------------------------------------------------
# colour


def test_sh_basis_is_orthonormal_on_the_sphere():
    """With unit coefficients, eval_sh returns the 16 basis functions; their Gram matrix under a
    product Gauss-Legendre x uniform-phi quadrature (exact for these degrees) is the identity."""
    xg, wg = np.polynomial.legendre.leggauss(12)
    nphi = 24
    phi = 2 * np.pi * np.arange(nphi) / nphi
    ct, ph = np.meshgrid(xg, phi, indexing="ij")
    st = np.sqrt(1 - ct**2)
    dirs = torch.tensor(np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3))
    wts = torch.tensor((wg[:, None] * np.full(nphi, 2 * np.pi / nphi)[None]).reshape(-1))
    P = dirs.shape[0]
    Y = torch.zeros(P, 16, dtype=F64)
    for b in range(16):
        sh = torch.zeros(P, 16, 3, dtype=F64)
        sh[:, b, :] = 1.0
        Y[:, b] = eval_sh(sh, dirs, 3)[:, 0]
    gram = (Y * wts[:, None]).T @ Y
    assert torch.allclose(gram, torch.eye(16, dtype=F64), atol=1e-10)


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_sh_colour_dc_roundtrip_and_clamp(backend):
    rgb = torch.tensor([[0.2, 0.5, 0.9], [-0.3, 0.1, 1.4]], dtype=F64)
    sh = rgb_to_sh(rgb)[:, None, :]
    d = torch.nn.functional.normalize(torch.randn(2, 3, dtype=F64), dim=-1)
    assert torch.allclose(sh_colour(sh, d, 0, clamp=False, backend=backend), rgb)
    assert torch.allclose(sh_colour(sh, d, 0, backend=backend), rgb.clamp(min=0))  # METHOD.md §12-A17
    # extra (inactive) coefficients are ignored
    sh4 = torch.cat([sh, torch.randn(2, 3, 3, dtype=F64)], 1)
    assert torch.allclose(sh_colour(sh4, d, 0, backend=backend), sh_colour(sh, d, 0, backend=backend))


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_gradcheck_eval_sh(degree):
    g = torch.Generator().manual_seed(degree)
    sh = torch.randn(5, 16, 3, dtype=F64, generator=g, requires_grad=True)
    means = torch.randn(5, 3, dtype=F64, generator=g, requires_grad=True)
    campos = torch.tensor([0.1, -0.2, -3.0], dtype=F64)
    assert gradcheck(lambda s, m: eval_sh(s, view_dirs(m, campos), degree), (sh, means))


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_sb_colour_values(backend):
    # lobe 0 points along +z with raw rgb 0 (rho = 0.1); lobe 1 points away (contributes 0).
    sh = rgb_to_sh(torch.tensor([[0.3, 0.4, 0.5]], dtype=F64))[:, None]
    sb = torch.zeros(1, 2, 6, dtype=F64)
    sb[0, 1, 3] = math.pi  # theta = pi: -z
    d = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    assert torch.allclose(sb_colour(sh, sb, d, backend=backend), torch.tensor([[0.4, 0.5, 0.6]], dtype=F64))
    # off-axis by angle t: 0.1 * cos(t)^(4 e^b~)
    t, bt = 0.6, 0.5
    sb[0, 0, 5] = bt
    sb[0, 0, 0] = 1.0  # red raw 1 -> softplus_beta(1)
    d2 = torch.tensor([[math.sin(t), 0.0, math.cos(t)]], dtype=F64)
    beta = 10 * math.log(2)
    rho = torch.tensor([math.log1p(math.exp(beta)) / beta, 0.1, 0.1], dtype=F64)
    exp = torch.tensor([0.3, 0.4, 0.5], dtype=F64) + rho * math.cos(t) ** (4 * math.exp(bt))
    assert torch.allclose(sb_colour(sh, sb, d2, backend=backend)[0], exp)
    # negative base colours are clamped before the lobes are added
    sh_neg = rgb_to_sh(torch.tensor([[-1.0, 0.4, 0.5]], dtype=F64))[:, None]
    assert torch.allclose(sb_colour(sh_neg, sb, d2, backend=backend)[0, 0], rho[0] * math.cos(t) ** (4 * math.exp(bt)))


def test_gradcheck_sb_colour():
    g = torch.Generator().manual_seed(7)
    n = 6
    sh = (0.3 * torch.randn(n, 4, 3, dtype=F64, generator=g)).requires_grad_(True)
    sb = torch.randn(n, 2, 6, dtype=F64, generator=g)
    sb[..., 5] *= 0.3
    sb.requires_grad_(True)
    means = torch.randn(n, 3, dtype=F64, generator=g, requires_grad=True)
    campos = torch.tensor([0.0, 0.0, -4.0], dtype=F64)
    dirs = view_dirs(means, campos).detach()
    # stay away from the kinks: max(0, v.mu) and the final clamp
    st = torch.sin(sb[..., 3])
    mu = torch.stack([st * torch.cos(sb[..., 4]), st * torch.sin(sb[..., 4]), torch.cos(sb[..., 3])], -1)
    assert ((mu * dirs[:, None]).sum(-1).abs() > BAND).all()
    c0 = 0.5 + eval_sh(sh, dirs, 1)
    assert (c0.abs() > BAND).all() and (sb_colour(sh, sb, dirs, 1, backend="torch") > BAND).all()
    assert gradcheck(lambda a, b, m: sb_colour(a, b, view_dirs(m, campos), 1, backend="torch"), (sh, sb, means))


# ----------------------------------------------------------------------------------------------
# peel, splat, composite


def _peel_scene():
    """8x8, 4 surfels with overlapping semi-transparent rims (seed checked below)."""
    sc = random_scene(8, 8, n_surfels=4, n_gaussians=6, seed=1, s_sigma_px=(0.6, 1.2))
    sp = _proj_s(sc)
    colours = torch.rand(4, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    return sc, sp, colours


def test_gradcheck_surfel_peel():
    sc, sp, colours = _peel_scene()
    _assert_surfel_band(sp, 8, 8)
    out = surfel_peel(sp.transmats, colours, sc.surfels.eps, sp.means2d, sp.radii, sp.valid, 8, 8,
                      background=sc.background, backend="torch")
    A = out.alphas
    # the scene exercises rims (gate open), opaque cores (gate closed) and rims in front of other layers
    assert ((A > 0) & (A < 1)).sum() > 10 and (A == 1).sum() > 10
    assert ((A[..., 0] > 0) & (A[..., 0] < 1) & (out.n_layers >= 2)).sum() >= 3

    def fn(tm, col, nrm):
        o = surfel_peel(tm, col, sc.surfels.eps, sp.means2d, sp.radii, sp.valid, 8, 8, background=sc.background,
                        normals=nrm, return_maps=True, backend="torch")
        return o.color, o.trans, o.depth, o.normal, o.alphas

    args = (sp.transmats.detach().clone().requires_grad_(True), colours.clone().requires_grad_(True),
            sp.normals.detach().clone().requires_grad_(True))
    assert gradcheck(fn, args)


def _splat_inputs():
    sc, sp, colours = _peel_scene()
    peel = surfel_peel(sp.transmats, colours, sc.surfels.eps, sp.means2d, sp.radii, sp.valid, 8, 8,
                       background=sc.background, backend="torch")
    gp = _proj_g(sc)
    gcol = torch.rand(6, 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    return sc, peel, gp, gcol


def test_gradcheck_gaussian_splat():
    sc, peel, gp, gcol = _splat_inputs()
    # depths and layer depths are constants here, so only the alpha cut can be crossed
    m = splat_margins(gp, peel, 8, 8)
    assert m["alpha"] > BAND, m
    trans = peel.trans.detach().clone()
    K = trans.shape[-1] - 1

    def fn(m2, con, op, col, t_mid):
        # T_0 = 1 is constant and T_K is never looked up: check the gradient of T_1..T_{K-1}
        tr = torch.cat([trans[..., :1], t_mid, trans[..., K:]], -1)
        o = gaussian_splat(m2, con, op, col, gp.depths, gp.radii, gp.valid, tr, peel.depths_adj, peel.d_cull,
                           backend="torch")
        return o.color, o.weight

    base = fn(gp.means2d, gp.conics, gp.opacities, gcol, trans[..., 1:K])
    assert (base[1] > 0).sum() > 20
    args = [t.detach().clone().requires_grad_(True)
            for t in (gp.means2d, gp.conics, gp.opacities, gcol, trans[..., 1:K])]
    assert gradcheck(fn, args)


def test_splat_trans_gradient_formula():
    """dL/dT_m = sum over contributing Gaussians with layer m of alpha (c . dL/dC_G + dL/dW_G)."""
    sc, peel, gp, gcol = _splat_inputs()
    trans = peel.trans.detach().clone().requires_grad_(True)
    o = gaussian_splat(gp.means2d, gp.conics, gp.opacities, gcol, gp.depths, gp.radii, gp.valid, trans,
                       peel.depths_adj, peel.d_cull, backend="torch")
    gC = torch.randn(8, 8, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    gW = torch.randn(8, 8, dtype=F64, generator=torch.Generator().manual_seed(1))
    ((o.color * gC).sum() + (o.weight * gW).sum()).backward()
    # brute-force expectation
    exp = torch.zeros(8, 8, trans.shape[-1], dtype=F64)
    for j in range(8):
        for i in range(8):
            for n in range(gp.means2d.shape[0]):
                if not gp.valid[n]:
                    continue
                dv = torch.tensor([i + 0.5, j + 0.5], dtype=F64) - gp.means2d[n]
                if dv.abs().max() > gp.radii[n]:
                    continue
                a, b, c = gp.conics[n]
                al = gp.opacities[n] * torch.exp(-0.5 * (a * dv[0] ** 2 + 2 * b * dv[0] * dv[1] + c * dv[1] ** 2))
                if al < 1 / 255 or not gp.depths[n] < peel.d_cull[j, i]:
                    continue
                mlay = int((peel.depths_adj[j, i, :-1] <= gp.depths[n]).sum())
                exp[j, i, mlay] += al * ((gcol[n] * gC[j, i]).sum() + gW[j, i])
    assert torch.allclose(trans.grad, exp, atol=1e-12)
    assert (exp[..., 1:].abs() > 0).any()


def test_gradcheck_composite():
    g = torch.Generator().manual_seed(0)
    cs = torch.rand(4, 5, 3, dtype=F64, generator=g, requires_grad=True)
    cg = torch.rand(4, 5, 3, dtype=F64, generator=g, requires_grad=True)
    wg = torch.rand(4, 5, dtype=F64, generator=g, requires_grad=True)
    assert gradcheck(composite, (cs, cg, wg))
    assert torch.allclose(composite(cs, cg, wg), (cs + cg) / (1 + wg)[..., None])


def test_gradcheck_full_chain_params_to_loss():
    sc = random_scene(8, 8, n_surfels=3, n_gaussians=5, seed=3, sh_degree=1, s_sigma_px=(0.7, 1.3))
    s, g = sc.surfels, sc.gaussians
    opts = RenderOptions(backend="torch", return_maps=True)
    out = render_dpges(s, g, sc.viewmat, sc.K, 8, 8, sc.background, opts)
    # smoothness certificates: surfels, Gaussians, colours, frustum clamp
    _assert_surfel_band(out.surfel_proj, 8, 8)
    m = splat_margins(out.gaussian_proj, out.peel, 8, 8)
    assert m["alpha"] > BAND and m["depth"] > BAND, m
    assert (out.surfel_colours > BAND).all() and (out.gaussian_colours > BAND).all()
    assert out.surfel_proj.valid.all() and out.gaussian_proj.valid.all()
    pc = g.means @ sc.viewmat[:3, :3].T + sc.viewmat[:3, 3]
    lim = 1.3 * 8 / (2 * float(sc.K[0, 0]))
    assert ((pc[:, :2] / pc[:, 2:]).abs() < lim - BAND).all()
    # the chain exercises both gradient paths: rims in front of Gaussians
    A = out.peel.alphas
    assert ((A > 0) & (A < 1)).any() and (out.splat.weight > 0).any()

    gen = torch.Generator().manual_seed(9)
    wc = torch.randn(8, 8, 3, dtype=F64, generator=gen)
    wt = torch.randn(8, 8, dtype=F64, generator=gen)
    wd = torch.randn(8, 8, dtype=F64, generator=gen)
    wn = torch.randn(8, 8, 3, dtype=F64, generator=gen)

    # Gaussians keep only their DC coefficient (the SH chain is checked on the surfels) to keep this fast.
    leaves = [t.detach().clone().requires_grad_(True) for t in (s.means, s.quats, s.scales, s.sh, g.means, g.quats,
                                                                 g.scales, g.opacities, g.sh[:, :1])]

    def loss(sm, sq, ss, ssh, gm, gq, gs, go, gsh):
        o = render_dpges(SurfelParams(sm, sq, ss, ssh, s.eps), GaussianParams(gm, gq, gs, go, gsh), sc.viewmat, sc.K,
                         8, 8, sc.background, opts)
        return ((o.color * wc).sum() + (o.peel.trans[..., -1] * wt).sum() + (o.peel.depth * wd).sum() * 0.1
                + (o.peel.normal * wn).sum())

    assert gradcheck(loss, leaves)
    # both gradient paths are live: surfel geometry gets gradient through the Gaussians' t_s
    leaves2 = [t.detach().clone().requires_grad_(True) for t in leaves]
    o = render_dpges(SurfelParams(leaves2[0], leaves2[1], leaves2[2], leaves2[3], s.eps),
                     GaussianParams(*leaves2[4:]), sc.viewmat, sc.K, 8, 8, sc.background, opts)
    (o.splat.color * wc).sum().backward()
    assert leaves2[0].grad.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# independent oracle


@pytest.mark.parametrize("seed,num_layers", [(0, 3), (6, 2), (11, 4)])
def test_matches_bruteforce_renderer(seed, num_layers):
    W, H = 12, 10
    sc = random_scene(W, H, n_surfels=5, n_gaussians=8, seed=seed, s_sigma_px=(0.7, 1.6), sh_degree=1)
    s, g = sc.surfels, sc.gaussians
    opts = RenderOptions(backend="torch", num_layers=num_layers)
    out = render_dpges(s, g, sc.viewmat, sc.K, W, H, sc.background, opts)
    _assert_surfel_band(out.surfel_proj, W, H)
    m = splat_margins(out.gaussian_proj, out.peel, W, H)
    assert m["alpha"] > 1e-6 and m["depth"] > 1e-6, m

    frags = bf.surfel_fragments(s.means.numpy(), s.quats.numpy(), s.scales.numpy(), sc.viewmat.numpy(),
                                sc.K.numpy(), W, H)
    foot = bf.gaussian_footprints(g.means.numpy(), g.quats.numpy(), g.scales.numpy(), g.opacities.numpy(),
                                  sc.viewmat.numpy(), sc.K.numpy(), W, H)
    ref = bf.render(frags, foot, out.surfel_colours.numpy(), s.eps.numpy(), out.gaussian_colours.numpy(), W, H,
                    sc.background.numpy(), num_layers=num_layers)
    p, sp_ = out.peel, out.splat
    assert (p.ids.numpy() == ref["ids"]).all()
    assert (p.n_layers.numpy() == ref["n_layers"]).all()
    assert ref["n_layers"].max() >= 2
    for name, mine in (("color_s", p.color), ("trans", p.trans), ("depths", p.depths),
                       ("depths_adj", p.depths_adj), ("d_cull", p.d_cull), ("color_g", sp_.color),
                       ("weight_g", sp_.weight), ("color", out.color)):
        a, b = mine.detach().numpy(), ref[name]
        assert (np.isinf(a) == np.isinf(b)).all(), name
        fin = np.isfinite(b)
        assert np.abs(a[fin] - b[fin]).max() < 1e-10, (name, np.abs(a[fin] - b[fin]).max())
    assert ref["weight_g"].max() > 0.1


def test_float32_agrees_with_float64():
    sc64 = random_scene(16, 16, n_surfels=5, n_gaussians=12, seed=2, sh_degree=1)
    sc32 = random_scene(16, 16, n_surfels=5, n_gaussians=12, seed=2, sh_degree=1, dtype=torch.float32)
    o64 = render_dpges(sc64.surfels, sc64.gaussians, sc64.viewmat, sc64.K, 16, 16, sc64.background,
                       RenderOptions(backend="torch"))
    o32 = render_dpges(sc32.surfels, sc32.gaussians, sc32.viewmat, sc32.K, 16, 16, sc32.background,
                       RenderOptions(backend="torch"))
    assert o32.color.dtype == torch.float32
    assert (o32.peel.ids == o64.peel.ids).float().mean() > 0.99
    assert (o32.color.double() - o64.color).abs().max() < 1e-3


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_reference_runs_on_cuda_and_matches_cpu():
    sc = random_scene(16, 16, n_surfels=5, n_gaussians=12, seed=2, sh_degree=1)
    scg = random_scene(16, 16, n_surfels=5, n_gaussians=12, seed=2, sh_degree=1, device="cuda")
    opts = RenderOptions(backend="auto", return_maps=True, return_score=True)
    oc = render_dpges(sc.surfels, sc.gaussians, sc.viewmat, sc.K, 16, 16, sc.background,
                      RenderOptions(backend="torch", return_maps=True, return_score=True))
    og = render_dpges(scg.surfels, scg.gaussians, scg.viewmat, scg.K, 16, 16, scg.background, opts)
    assert og.color.is_cuda
    assert torch.allclose(og.color.cpu(), oc.color, atol=1e-10)
    assert (og.peel.ids.cpu() == oc.peel.ids).all()
    assert torch.allclose(og.splat.score.cpu(), oc.splat.score, atol=1e-10)
