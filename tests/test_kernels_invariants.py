"""Invariants and edge cases of the DP-GES rendering model (reference backend)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import kernel_bruteforce as bf
from kernel_scenes import random_scene, splat_margins
from dpges.kernels.colour import eval_sh
from dpges.kernels.composite import GaussianParams, RenderOptions, SurfelParams, composite, render_dpges
from dpges.kernels.peel import surfel_peel
from dpges.kernels.projection import camera_position, project_gaussians, project_surfels
from dpges.kernels.splat import gaussian_splat
from dpges.kernels.validate import KernelInputError

F64 = torch.float64
TORCH = RenderOptions(backend="torch")


def _render(sc, **kw):
    return render_dpges(sc.surfels, sc.gaussians, sc.viewmat, sc.K, sc.width, sc.height, sc.background,
                        RenderOptions(backend="torch", **kw))


def _subset(p, idx):
    """Rows ``idx`` of a SurfelParams / GaussianParams."""
    return type(p)(**{k: (v[idx] if isinstance(v, torch.Tensor) else v) for k, v in vars(p).items()})


def _cat(p, q):
    return type(p)(**{k: (torch.cat([v, getattr(q, k)]) if isinstance(v, torch.Tensor) else v)
                      for k, v in vars(p).items()})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("num_layers", [1, 2, 3, 4])
def test_surfel_weights_sum_to_one(dtype, num_layers):
    sc = random_scene(16, 16, n_surfels=8, n_gaussians=4, seed=num_layers, dtype=dtype, s_sigma_px=(0.8, 2.0))
    out = _render(sc, num_layers=num_layers)
    A, T = out.peel.alphas, out.peel.trans
    ws = (A * T[..., :-1]).sum(-1) + T[..., -1]
    assert (ws - 1).abs().max() < 1e-6
    assert (T[..., 0] == 1).all() and (T[..., 1:] <= T[..., :-1]).all() and (T >= 0).all()
    assert out.peel.n_layers.max() == num_layers  # the scene is deep enough to fill every layer
    assert A.shape == (16, 16, num_layers) and out.color.dtype == dtype


def test_gaussian_pass_is_permutation_invariant():
    sc = random_scene(16, 16, n_surfels=5, n_gaussians=20, seed=3, sh_degree=1)
    base = _render(sc, return_score=True)
    perm = torch.randperm(20, generator=torch.Generator().manual_seed(0))
    sc.gaussians = _subset(sc.gaussians, perm)
    out = _render(sc, return_score=True)
    assert torch.allclose(out.color, base.color, atol=1e-13, rtol=0)
    assert torch.allclose(out.splat.weight, base.splat.weight, atol=1e-13, rtol=0)
    assert torch.allclose(out.splat.score, base.splat.score[perm], atol=1e-15, rtol=0)
    assert base.splat.weight.max() > 0.5


@pytest.mark.parametrize("order", [[0, 1, 2], [2, 1, 0], [1, 2, 0]])
def test_equal_depth_surfels_peel_as_two_layers_in_id_order(order):
    sc = random_scene(12, 12, n_surfels=2, n_gaussians=0, seed=4, s_sigma_px=(1.5, 2.5))
    # surfels 0 and 2 of the base list are identical copies: same z at every pixel
    s = _cat(sc.surfels, _subset(sc.surfels, torch.tensor([0])))
    s = _subset(s, torch.tensor(order))
    pos = {o: i for i, o in enumerate(order)}
    a, b = sorted((pos[0], pos[2]))  # the two copies' new ids
    sp = project_surfels(s.means, s.quats, s.scales, sc.viewmat, sc.K, 12, 12)
    cols = torch.eye(3, dtype=F64)
    out = surfel_peel(sp.transmats, cols, s.eps, sp.means2d, sp.radii, sp.valid, 12, 12,
                      background=sc.background, backend="torch")
    ids, D = out.ids, out.depths
    hit = (ids == a).any(-1)
    assert hit.sum() > 10
    for j, i in zip(*torch.nonzero(hit, as_tuple=True)):
        lay = list(ids[j, i])
        ka = lay.index(a)
        assert ka + 1 < 3 and lay[ka + 1] == b  # the larger id directly behind, same depth
        assert D[j, i, ka] == D[j, i, ka + 1]
    assert not ((ids == b).any(-1) & ~hit).any()


def _ges_joint_reference(sc, cols_s, cols_g):
    """GES's joint render, independent of DP-GES: opaque surfels (nearest fragment under (z, id)),
    Gaussians counted with weight alpha iff d < z_1 + eps_1, C = (C_surf + C_G) / (1 + W_G)."""
    s, g = sc.surfels, sc.gaussians
    frags = bf.surfel_fragments(s.means.numpy(), s.quats.numpy(), s.scales.numpy(), sc.viewmat.numpy(),
                                sc.K.numpy(), sc.width, sc.height)
    foot = bf.gaussian_footprints(g.means.numpy(), g.quats.numpy(), g.scales.numpy(), g.opacities.numpy(),
                                  sc.viewmat.numpy(), sc.K.numpy(), sc.width, sc.height)
    img = np.zeros((sc.height, sc.width, 3))
    margin_hits = 0  # Gaussians behind the surfel but within its margin that still count
    for j in range(sc.height):
        for i in range(sc.width):
            if frags[j][i]:
                z, n, _ = min(frags[j][i], key=lambda f: (f[0], f[1]))
                c_surf, z_front, limit = cols_s[n], z, z + float(s.eps[n])
            else:
                c_surf, z_front, limit = sc.background.numpy(), math.inf, math.inf
            cg, wg = np.zeros(3), 0.0
            for n, fp in enumerate(foot):
                if fp is None:
                    continue
                m2, conic, op, dep, rad = fp
                dv = np.array([i + 0.5, j + 0.5]) - m2
                if max(abs(dv[0]), abs(dv[1])) > rad:
                    continue
                a = op * math.exp(-0.5 * dv @ conic @ dv)
                if a >= 1 / 255 and dep < limit:
                    cg += a * cols_g[n]
                    wg += a
                    margin_hits += int(dep >= z_front)
            img[j, i] = (c_surf + cg) / (1 + wg)
    return img, margin_hits


def test_w255_one_layer_reduces_to_ges_joint_render():
    sc = random_scene(12, 12, n_surfels=4, n_gaussians=12, seed=5, s_sigma_px=(1.0, 2.0), s_eps=0.3)
    out = _render(sc, num_layers=1, w=255.0)
    assert (out.peel.alphas[out.peel.n_layers > 0] == 1).all()  # opaque inside the support
    m = splat_margins(out.gaussian_proj, out.peel, 12, 12)
    assert m["depth"] > 1e-6 and m["alpha"] > 1e-6
    ref, margin_hits = _ges_joint_reference(sc, out.surfel_colours.numpy(), out.gaussian_colours.numpy())
    assert np.abs(out.color.numpy() - ref).max() < 1e-10
    assert margin_hits > 0  # the margin matters in this scene


def test_without_surfels_the_gaussian_pass_is_normalised_weighted_splatting():
    sc = random_scene(12, 10, n_surfels=0, n_gaussians=10, seed=6)
    out = _render(sc)
    assert (out.peel.trans == 1).all() and torch.isinf(out.peel.d_cull).all() and (out.peel.ids == -1).all()
    assert torch.equal(out.peel.color, sc.background.expand(10, 12, 3))
    g = sc.gaussians
    foot = bf.gaussian_footprints(g.means.numpy(), g.quats.numpy(), g.scales.numpy(), g.opacities.numpy(),
                                  sc.viewmat.numpy(), sc.K.numpy(), 12, 10)
    cols = out.gaussian_colours.numpy()
    for j in range(10):
        for i in range(12):
            num, den = sc.background.numpy().copy(), 1.0
            for n, (m2, conic, op, _, rad) in enumerate(foot):  # all Gaussians are in front
                dv = np.array([i + 0.5, j + 0.5]) - m2
                a = op * math.exp(-0.5 * dv @ conic @ dv)
                if max(abs(dv[0]), abs(dv[1])) <= rad and a >= 1 / 255:
                    num += a * cols[n]
                    den += a
            assert np.abs(out.color[j, i].numpy() - num / den).max() < 1e-12


@pytest.mark.parametrize("n_s,n_g", [(0, 0), (0, 5), (5, 0)])
def test_empty_scenes(n_s, n_g):
    sc = random_scene(10, 8, n_surfels=n_s, n_gaussians=n_g, seed=1)
    leaves = []
    for p in (sc.surfels, sc.gaussians):
        for k in ("means", "quats", "scales"):
            t = getattr(p, k).clone().requires_grad_(True)
            setattr(p, k, t)
            leaves.append(t)
    out = _render(sc)
    assert out.color.shape == (8, 10, 3) and torch.isfinite(out.color).all()
    if n_s == 0 and n_g == 0:
        assert torch.equal(out.color, sc.background.expand(8, 10, 3))
    if n_g == 0:
        assert torch.equal(out.color, out.peel.color) and (out.splat.weight == 0).all()
    out.color.sum().backward()
    for t in leaves:
        assert t.grad is None or torch.isfinite(t.grad).all()


def test_primitives_behind_the_camera_contribute_nothing():
    sc = random_scene(12, 12, n_surfels=4, n_gaussians=8, seed=7)
    base = _render(sc)
    campos = camera_position(sc.viewmat)
    # mirror copies through the camera centre (behind it), plus copies straddling the near plane
    s_b = _subset(sc.surfels, torch.arange(4))
    s_b.means = 2 * campos - s_b.means
    g_b = _subset(sc.gaussians, torch.arange(8))
    g_b.means = 2 * campos - g_b.means
    g_n = _subset(sc.gaussians, torch.arange(2))
    fwd = sc.viewmat[2, :3]
    g_n.means = campos + 0.1 * fwd + 0.01 * torch.randn(2, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    sc.surfels = _cat(sc.surfels, s_b)
    sc.gaussians = _cat(_cat(sc.gaussians, g_b), g_n)
    out = _render(sc)
    assert not out.surfel_proj.valid[4:].any() and not out.gaussian_proj.valid[8:].any()
    assert torch.equal(out.color, base.color)
    assert torch.equal(out.peel.ids, base.peel.ids)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [1e-7, 1e3])
def test_extreme_scales_stay_finite(dtype, scale):
    sc = random_scene(12, 12, n_surfels=4, n_gaussians=6, seed=8, dtype=dtype)
    # half of each set gets the extreme scale; a huge surfel crosses the camera plane
    sc.surfels.scales = sc.surfels.scales.clone()
    sc.surfels.scales[:2] = scale
    sc.gaussians.scales = sc.gaussians.scales.clone()
    sc.gaussians.scales[:3] = scale
    leaves = []
    for p in (sc.surfels, sc.gaussians):
        for k in ("means", "quats", "scales", "sh"):
            t = getattr(p, k).clone().requires_grad_(True)
            setattr(p, k, t)
            leaves.append(t)
    sc.gaussians.opacities = sc.gaussians.opacities.clone().requires_grad_(True)
    leaves.append(sc.gaussians.opacities)
    out = _render(sc, return_maps=True, return_score=True)
    for t in (out.color, out.peel.trans, out.peel.depth, out.peel.normal, out.splat.weight, out.splat.score):
        assert torch.isfinite(t).all()
    (out.color.sum() + out.peel.depth.sum()).backward()
    for t in leaves:
        assert torch.isfinite(t.grad).all()
    if scale > 1:
        assert (out.peel.ids[..., 0] >= 0).all()  # the huge surfel covers the whole view


def test_nan_and_malformed_inputs_raise_kernel_input_error():
    sc = random_scene(8, 8, n_surfels=3, n_gaussians=3, seed=0)
    s, g = sc.surfels, sc.gaussians
    sp = project_surfels(s.means, s.quats, s.scales, sc.viewmat, sc.K, 8, 8)
    gp = project_gaussians(g.means, g.quats, g.scales, g.opacities, sc.viewmat, sc.K, 8, 8)
    cols = torch.rand(3, 3, dtype=F64)
    peel = surfel_peel(sp.transmats, cols, s.eps, sp.means2d, sp.radii, sp.valid, 8, 8,
                       background=sc.background, backend="torch")

    def nan_at(t, idx=0):
        t = t.clone()
        t.view(-1)[idx] = float("nan")
        return t

    cases = [
        ("means", lambda: project_surfels(nan_at(s.means), s.quats, s.scales, sc.viewmat, sc.K, 8, 8)),
        ("viewmat", lambda: project_surfels(s.means, s.quats, s.scales, nan_at(sc.viewmat), sc.K, 8, 8)),
        ("scales", lambda: project_surfels(s.means, s.quats, s.scales[:, :1], sc.viewmat, sc.K, 8, 8)),
        ("width", lambda: project_surfels(s.means, s.quats, s.scales, sc.viewmat, sc.K, 0, 8)),
        ("opacities", lambda: project_gaussians(g.means, g.quats, g.scales, nan_at(g.opacities), sc.viewmat,
                                                sc.K, 8, 8)),
        ("quats", lambda: project_gaussians(g.means, g.quats.float(), g.scales, g.opacities, sc.viewmat, sc.K,
                                            8, 8)),
        ("colours", lambda: surfel_peel(sp.transmats, nan_at(cols), s.eps, sp.means2d, sp.radii, sp.valid, 8, 8,
                                        background=sc.background, backend="torch")),
        ("transmats", lambda: surfel_peel(sp.transmats.clone().fill_(float("inf")), cols, s.eps, sp.means2d,
                                          sp.radii, sp.valid, 8, 8, background=sc.background, backend="torch")),
        ("valid", lambda: surfel_peel(sp.transmats, cols, s.eps, sp.means2d, sp.radii, sp.valid.int(), 8, 8,
                                      background=sc.background, backend="torch")),
        ("num_layers", lambda: surfel_peel(sp.transmats, cols, s.eps, sp.means2d, sp.radii, sp.valid, 8, 8,
                                           background=sc.background, num_layers=5, backend="torch")),
        ("conics", lambda: gaussian_splat(gp.means2d, nan_at(gp.conics), gp.opacities, cols, gp.depths, gp.radii,
                                          gp.valid, peel.trans, peel.depths_adj, peel.d_cull, backend="torch")),
        ("trans", lambda: gaussian_splat(gp.means2d, gp.conics, gp.opacities, cols, gp.depths, gp.radii,
                                         gp.valid, nan_at(peel.trans), peel.depths_adj, peel.d_cull,
                                         backend="torch")),
        ("d_cull", lambda: gaussian_splat(gp.means2d, gp.conics, gp.opacities, cols, gp.depths, gp.radii,
                                          gp.valid, peel.trans, peel.depths_adj, nan_at(peel.d_cull),
                                          backend="torch")),
        ("w_g", lambda: composite(peel.color, peel.color, nan_at(peel.d_cull.clamp(max=1.0)))),
        ("dirs", lambda: eval_sh(s.sh, nan_at(s.means), 0)),
        ("degree", lambda: eval_sh(s.sh, s.means, 2)),
    ]
    for name, call in cases:
        with pytest.raises(KernelInputError, match=name):
            call()
    assert issubclass(KernelInputError, ValueError)
    # +inf is legal in the layer depths and d_cull (missing layers)
    assert torch.isinf(peel.d_cull).any()
    gaussian_splat(gp.means2d, gp.conics, gp.opacities, cols, gp.depths, gp.radii, gp.valid, peel.trans,
                   peel.depths_adj, peel.d_cull, backend="torch")


def test_num_layers_prefix_property():
    """The first k layers do not depend on how many are peeled: K=4 extends K=1..3."""
    sc = random_scene(16, 16, n_surfels=8, n_gaussians=6, seed=2, s_sigma_px=(0.8, 2.0))
    outs = {k: _render(sc, num_layers=k) for k in (1, 2, 3, 4)}
    full = outs[4].peel
    assert (full.n_layers == 4).any()
    for k in (1, 2, 3):
        p = outs[k].peel
        assert torch.equal(p.ids, full.ids[..., :k])
        assert torch.equal(p.depths, full.depths[..., :k])
        assert torch.allclose(p.trans, full.trans[..., : k + 1], atol=1e-15)
        assert torch.equal(p.n_layers, full.n_layers.clamp(max=k))
    # more layers change the picture only where the extra layers are visible
    diff = (outs[3].peel.color - outs[4].peel.color).abs().amax(-1)
    assert (diff[outs[3].peel.trans[..., 3] == 0] < 1e-15).all()
    assert (diff > 1e-6).any()


def test_trans_grad_switch():
    sc = random_scene(12, 12, n_surfels=5, n_gaussians=10, seed=3, s_sigma_px=(0.8, 1.6))
    s, g = sc.surfels, sc.gaussians
    res = {}
    for tg in (True, False):
        means = s.means.clone().requires_grad_(True)
        sp_ = SurfelParams(means, s.quats, s.scales, s.sh, s.eps)
        gq = GaussianParams(g.means, g.quats, g.scales, g.opacities.clone().requires_grad_(True), g.sh)
        out = render_dpges(sp_, gq, sc.viewmat, sc.K, 12, 12, sc.background,
                           RenderOptions(backend="torch", trans_grad=tg))
        out.peel.trans.retain_grad()
        out.splat.color.sum().backward()  # reaches the surfels only through t_s
        res[tg] = (out.color.detach(), means.grad, out.peel.trans.grad)
    assert torch.equal(res[True][0], res[False][0])
    assert res[True][1].abs().sum() > 0 and res[True][2].abs().sum() > 0
    assert res[False][1] is None or (res[False][1] == 0).all()
    assert res[False][2] is None or (res[False][2] == 0).all()


def test_gaussian_params_dataclass_roundtrip():
    """GaussianParams / SurfelParams accept spherical-beta colours (Full model) end to end."""
    sc = random_scene(10, 10, n_surfels=3, n_gaussians=6, seed=9, sb_lobes=2)
    assert sc.surfels.sb is not None and isinstance(sc.gaussians, GaussianParams)
    out = _render(sc)
    sc.surfels.sb = None
    sc.gaussians.sb = None
    out2 = _render(sc)
    assert torch.isfinite(out.color).all()
    # lobes only add colour (rho >= 0) before the final clamp
    assert (out.gaussian_colours >= out2.gaussian_colours - 1e-12).all()
    assert (out.gaussian_colours > out2.gaussian_colours + 1e-6).any()
