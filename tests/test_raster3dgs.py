"""Tests of the sorted 3DGS rasterizer (dpges.kernels.raster3dgs), stage B.

Oracles: finite differences (gradcheck, float64, on scenes checked to be away from the model's
discontinuities), an independent per-pixel numpy/Python loop, and the PyTorch reference vs the
compiled kernel (float64 to ~1e-10; float32 with boundary pixels excluded and counted).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dpges.kernels.projection import project_gaussians
from dpges.kernels.raster3dgs import (
    MAX_ALPHA,
    MIN_ALPHA,
    MIN_TRANS,
    _pair_alpha,
    candidate_pairs,
    means2d_grad_to_ndc,
    rasterize_3dgs,
)
from dpges.kernels.validate import KernelInputError

BACKENDS = ["torch", "cpp"]
DIFF_OUTPUTS = ["color", "alpha", "depth_sum", "depth_expected"]
GRAD_INPUTS = ["means2d", "conics", "opacities", "colours", "depths", "background"]
BAND = 1e-3
"""Normalised distance to a discontinuity below which a pixel counts as 'on a boundary':
|v/(1/255) - 1|, |v/0.99 - 1|, |T_next/1e-4 - 1| and (in pixels) |r - |d|_inf|."""


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------


def screen_scene(width, height, n, seed, dtype=torch.float64, sigma_px=(0.6, 4.0), opacity=(0.1, 0.95),
                 box_k=(2.0, 3.4), n_invalid=0, tie=False, background=(0.2, 0.3, 0.4)):
    """Random screen-space Gaussians (means2d, conics, ...) as rasterize_3dgs keyword arguments.

    Covariance R diag(s1^2, s2^2) R^T + 0.1 I (the mip filter), conic = its inverse, radius
    ceil(k sqrt(lambda_max)) with k in ``box_k`` (k < 3.4 makes the box clip visible pixels, so
    the box test is exercised).  Means spill 3 px over the image border.  The last ``n_invalid``
    Gaussians are invalid with zeroed entries (as project_gaussians emits them).  ``tie`` gives
    Gaussians 0 and 1 the same depth (order by index).
    """
    g = torch.Generator().manual_seed(seed)
    r64 = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    means2d = torch.stack([-3 + (width + 6) * r64(n), -3 + (height + 6) * r64(n)], -1)
    s = sigma_px[0] + (sigma_px[1] - sigma_px[0]) * r64(n, 2)
    th = math.pi * r64(n)
    c, sn = torch.cos(th), torch.sin(th)
    R = torch.stack([torch.stack([c, -sn], -1), torch.stack([sn, c], -1)], -2)
    cov = R @ torch.diag_embed(s * s) @ R.transpose(1, 2) + 0.1 * torch.eye(2, dtype=torch.float64)
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    lam = torch.linalg.eigvalsh(cov)[:, -1]
    k = box_k[0] + (box_k[1] - box_k[0]) * r64(n)
    radii = torch.ceil(k * torch.sqrt(lam))
    opac = opacity[0] + (opacity[1] - opacity[0]) * r64(n)
    depths = 1.0 + 4.0 * r64(n)
    if tie and n > 1:
        depths[1] = depths[0]
    colours = r64(n, 3)
    valid = torch.ones(n, dtype=torch.bool)
    if n_invalid:
        valid[n - n_invalid:] = False
        for t in (means2d, conics, radii, opac, depths):
            t[n - n_invalid:] = 0
    kw = dict(means2d=means2d, conics=conics, opacities=opac, colours=colours, depths=depths, radii=radii,
              valid=valid, width=width, height=height, background=torch.tensor(background, dtype=torch.float64))
    return {k: (v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in kw.items()}


def saturating_scene(width, height, n, seed, dtype=torch.float64):
    """Many large, nearly opaque Gaussians: T reaches the early-termination threshold."""
    return screen_scene(width, height, n, seed, dtype, sigma_px=(3.0, 8.0), opacity=(0.6, 0.98), box_k=(3.4, 3.4))


def brute_force(kw):
    """Independent per-pixel loop (numpy over Gaussians, Python over the sorted contributors).

    Returns float64 numpy arrays: color (H,W,3) incl. background, alpha, depth_sum (H,W),
    max_weight (M,), n_pixels (M,), and margin (H,W): the smallest normalised distance of any
    decision at the pixel to its threshold (see BAND).
    """
    f = lambda t: t.detach().double().numpy()  # noqa: E731
    m, q, o, col, d, r = (f(kw[k]) for k in ("means2d", "conics", "opacities", "colours", "depths", "radii"))
    valid = kw["valid"].numpy()
    bg = f(kw["background"])
    W, H = kw["width"], kw["height"]
    n = m.shape[0]
    order = np.lexsort((np.arange(n), d))  # by depth, ties by index
    m, q, o, col, d, r, valid = m[order], q[order], o[order], col[order], d[order], r[order], valid[order]
    color = np.zeros((H, W, 3))
    alpha = np.zeros((H, W))
    dsum = np.zeros((H, W))
    margin = np.full((H, W), np.inf)
    maxw = np.zeros(n)
    npix = np.zeros(n, dtype=np.int64)
    for j in range(H):
        for i in range(W):
            dx = (i + 0.5) - m[:, 0]
            dy = (j + 0.5) - m[:, 1]
            power = -0.5 * (q[:, 0] * dx * dx + 2 * q[:, 1] * dx * dy + q[:, 2] * dy * dy)
            v = o * np.exp(power)
            live = valid & (r > 0)
            dinf = np.maximum(np.abs(dx), np.abs(dy))
            inbox = live & (dinf <= r)
            mg = [np.inf]
            edge = live & (v >= MIN_ALPHA * (1 - 10 * BAND))  # crossing the box edge would matter
            if edge.any():
                mg.append(np.abs(r[edge] - dinf[edge]).min())
            if inbox.any():
                mg.append(np.abs(v[inbox] / MIN_ALPHA - 1).min())
                mg.append(np.abs(v[inbox] / MAX_ALPHA - 1).min())
            T, c, ds = 1.0, np.zeros(3), 0.0
            for k in np.flatnonzero(inbox & (power <= 0) & (v >= MIN_ALPHA)):
                a = min(MAX_ALPHA, v[k])
                tn = T * (1 - a)
                mg.append(abs(tn / MIN_TRANS - 1))
                if tn < MIN_TRANS:
                    break
                w = a * T
                c += w * col[k]
                ds += w * d[k]
                gi = order[k]
                maxw[gi] = max(maxw[gi], w)
                npix[gi] += 1
                T = tn
            color[j, i] = c + T * bg
            alpha[j, i] = 1 - T
            dsum[j, i] = ds
            margin[j, i] = min(mg)
    return dict(color=color, alpha=alpha, depth_sum=dsum, max_weight=maxw, n_pixels=npix, margin=margin)


def safe_scene(make, max_tries=60, **kw):
    """The first seed whose scene keeps every pixel at least BAND away from a discontinuity."""
    for seed in range(max_tries):
        sc = make(seed=seed, **kw)
        if brute_force(sc)["margin"].min() > BAND:
            return sc
    raise AssertionError("no scene away from the discontinuities found")


def leafs(kw, dtype=None):
    out = {}
    for k, v in kw.items():
        if torch.is_tensor(v) and v.is_floating_point():
            v = v.detach().clone()
            if dtype is not None:
                v = v.to(dtype)
            if k in GRAD_INPUTS:
                v.requires_grad_(True)
        out[k] = v
    return out


def run(kw, backend, weights=None, seed=0):
    """Render, backprop a random linear loss of all outputs; returns (output, {input: grad})."""
    kw = leafs(kw)
    out = rasterize_3dgs(**kw, backend=backend)
    g = torch.Generator().manual_seed(seed + 99)
    loss = 0
    for name in DIFF_OUTPUTS:
        t = getattr(out, name)
        w = torch.rand(t.shape, generator=g, dtype=torch.float64).to(t.dtype)
        if weights is not None:
            w = w * (weights[..., None] if t.dim() == 3 else weights).to(t.dtype)
        loss = loss + (w * t).sum()
    loss.backward()
    return out, {k: kw[k].grad for k in GRAD_INPUTS}


def assert_rel(a, b, rtol, what):
    scale = b.detach().abs().max().clamp(min=1e-30)
    err = float((a - b).detach().abs().max() / scale)
    assert err <= rtol, f"{what}: max error {err:.3g} of max |ref| (tolerance {rtol:g})"


# ---------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_float64(backend):
    """Finite differences agree with the backward (reference autograd and hand-written C++)."""
    sc = safe_scene(screen_scene, width=11, height=9, n=6)
    names = GRAD_INPUTS
    inputs = tuple(sc[k].detach().clone().requires_grad_(True) for k in names)
    fixed = {k: v for k, v in sc.items() if k not in names}

    def fn(*xs):
        out = rasterize_3dgs(**dict(zip(names, xs)), **fixed, backend=backend)
        return tuple(getattr(out, k) for k in DIFF_OUTPUTS)

    assert fn(*inputs)[1].max() > 0.5  # the scene is not empty
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_brute_force(backend):
    """Outputs and per-Gaussian statistics equal an independent per-pixel loop (with a depth tie,
    invalid Gaussians, box-clipped Gaussians and partial 16x16 tiles)."""
    sc = screen_scene(21, 18, 40, seed=3, n_invalid=4, tie=True)
    bf = brute_force(sc)
    assert bf["margin"].min() > 1e-9  # no decision is ambiguous in float64
    out = rasterize_3dgs(**sc, backend=backend)
    for k in ("color", "alpha", "depth_sum", "max_weight"):
        np.testing.assert_allclose(getattr(out, k).numpy(), bf[k], rtol=1e-12, atol=1e-12, err_msg=k)
    np.testing.assert_array_equal(out.n_pixels.numpy(), bf["n_pixels"])
    assert out.n_pixels[-4:].sum() == 0  # invalid Gaussians never blend
    a = out.alpha
    ref = torch.where(a > 0, out.depth_sum / torch.where(a > 0, a, 1), 0)
    torch.testing.assert_close(out.depth_expected, ref, rtol=1e-14, atol=0)


def test_cpp_matches_reference_float64():
    """Compiled kernel == reference (outputs and all gradients) in float64."""
    sc = screen_scene(45, 37, 160, seed=5, n_invalid=8, tie=True)
    assert brute_force(sc)["margin"].min() > 1e-9  # no decision is ambiguous in float64
    o_t, g_t = run(sc, "torch")
    o_c, g_c = run(sc, "cpp")
    for k in DIFF_OUTPUTS + ["max_weight"]:
        assert_rel(getattr(o_c, k), getattr(o_t, k), 1e-12, k)
    assert torch.equal(o_c.n_pixels, o_t.n_pixels)
    for k in GRAD_INPUTS:
        assert g_t[k].abs().max() > 0, k
        assert_rel(g_c[k], g_t[k], 1e-10, f"grad {k}")


@pytest.mark.parametrize("saturating", [False, True])
def test_float32_matches_float64_away_from_boundaries(saturating):
    """float32 (compiled and reference) vs the float64 reference.

    Pixels with any decision within BAND of its threshold (in float64) may legitimately differ
    (a pair on the other side of 1/255, 0.99, T = 1e-4 or the box edge); they are excluded from
    the comparison (zero loss weight, gsplat-style) and counted (11 of 3072 and 23 of 1320
    here).  Tolerances: outputs 1e-5 of max(1, max |ref|), gradients 1e-5 of the largest entry;
    measured errors are <= 1e-6 for both backends (float32 eps 6e-8 times tens of operations),
    including the saturating scene where the backward recovers T down from 1e-4 by division.
    """
    if saturating:
        sc = saturating_scene(40, 33, 120, seed=2)
    else:
        sc = screen_scene(64, 48, 300, seed=11, n_invalid=10)
    margin = torch.from_numpy(brute_force(sc)["margin"])
    keep = (margin > BAND).double()
    n_excl = int((keep == 0).sum())
    assert n_excl <= 0.05 * keep.numel(), f"{n_excl} boundary pixels of {keep.numel()}"
    o64, g64 = run(sc, "torch", keep)
    for backend in BACKENDS:
        o32, g32 = run(leafs(sc, torch.float32), backend, keep)
        for k in DIFF_OUTPUTS:
            a, b = getattr(o32, k).double(), getattr(o64, k)
            m = keep if a.dim() == 2 else keep[..., None]
            err = float(((a - b).abs() * m).detach().max())
            assert err <= 1e-5 * max(1.0, float(b.detach().abs().max())), f"{backend} {k}: {err:.3g}"
        for k in GRAD_INPUTS:
            assert_rel(g32[k].double(), g64[k], 1e-5, f"{backend} float32 grad {k}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_saturation_early_termination(backend):
    """A scene where T reaches the 1e-4 threshold: terminates as 3DGS does, matches brute force,
    and the compiled gradients equal the reference's."""
    sc = saturating_scene(40, 33, 120, seed=2)
    bf = brute_force(sc)
    assert bf["margin"].min() > 1e-9  # no decision is ambiguous in float64
    out = rasterize_3dgs(**sc, backend=backend)
    t_final = 1 - out.alpha
    assert float(t_final.min()) >= MIN_TRANS
    assert float((t_final < 1e-3).double().mean()) > 0.2  # many pixels saturate
    # Gaussians hidden behind saturated pixels are evaluated but not blended there.
    gid, col, row = candidate_pairs(sc["means2d"], sc["opacities"], sc["radii"], sc["valid"], 40, 33)
    pw, v, _ = _pair_alpha(sc["means2d"], sc["conics"], sc["opacities"], gid, col, row)
    n_cand = int(((pw <= 0) & (v >= MIN_ALPHA)).sum())
    assert int(out.n_pixels.sum()) < 0.8 * n_cand
    for k in ("color", "alpha", "depth_sum", "max_weight"):
        np.testing.assert_allclose(getattr(out, k).numpy(), bf[k], rtol=1e-11, atol=1e-12, err_msg=k)
    np.testing.assert_array_equal(out.n_pixels.numpy(), bf["n_pixels"])
    if backend == "cpp":
        keep = torch.from_numpy(bf["margin"] > BAND).double()
        _, g_t = run(sc, "torch", keep)
        _, g_c = run(sc, "cpp", keep)
        for k in GRAD_INPUTS:
            assert_rel(g_c[k], g_t[k], 1e-10, f"grad {k}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_permutation_invariance(backend):
    """Reordering the inputs (distinct depths) gives the same image and permuted gradients."""
    sc = screen_scene(30, 26, 80, seed=7)
    perm = torch.randperm(80, generator=torch.Generator().manual_seed(1))
    sp = {k: (v[perm] if torch.is_tensor(v) and v.dim() > 0 and v.shape[0] == 80 else v) for k, v in sc.items()}
    o1, g1 = run(sc, backend)
    o2, g2 = run(sp, backend)
    for k in DIFF_OUTPUTS:
        torch.testing.assert_close(getattr(o2, k), getattr(o1, k), rtol=1e-13, atol=1e-13)
    assert torch.equal(o2.n_pixels, o1.n_pixels[perm])
    for k in GRAD_INPUTS:
        ref = g1[k] if k == "background" else g1[k][perm]
        torch.testing.assert_close(g2[k], ref, rtol=1e-11, atol=1e-13)


def test_cpp_deterministic_across_thread_counts():
    """The compiled gradients are bitwise identical for 1 and 2 threads (no float atomics)."""
    sc = screen_scene(50, 40, 200, seed=9, dtype=torch.float32)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        o1, g1 = run(sc, "cpp")
        torch.set_num_threads(2)
        o2, g2 = run(sc, "cpp")
    finally:
        torch.set_num_threads(old)
    assert torch.equal(o1.color, o2.color)
    for k in GRAD_INPUTS:
        assert torch.equal(g1[k], g2[k]), k


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n", [0, 5])
def test_empty_scene_gives_background(backend, n):
    """No Gaussians, or only invalid ones: background colour, zero alpha and depth."""
    sc = screen_scene(17, 9, n, seed=0, n_invalid=n)
    out = rasterize_3dgs(**sc, backend=backend)
    torch.testing.assert_close(out.color, sc["background"].expand(9, 17, 3), rtol=0, atol=0)
    assert float(out.alpha.abs().max()) == 0 and float(out.depth_sum.abs().max()) == 0
    assert out.max_weight.shape == (n,) and out.n_pixels.shape == (n,)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("field", ["means2d", "conics", "opacities", "colours", "depths", "radii", "background"])
def test_nan_input_is_a_clear_error(backend, field):
    sc = screen_scene(8, 8, 4, seed=0)
    sc[field] = sc[field].clone()
    sc[field].view(-1)[0] = float("nan")
    with pytest.raises(KernelInputError, match=field):
        rasterize_3dgs(**sc, backend=backend)


def test_bad_shapes_and_devices_are_clear_errors():
    sc = screen_scene(8, 8, 4, seed=0)
    bad = dict(sc, conics=sc["conics"][:, :2])
    with pytest.raises(KernelInputError, match="conics"):
        rasterize_3dgs(**bad)
    bad = dict(sc, valid=sc["valid"].float())
    with pytest.raises(KernelInputError, match="valid"):
        rasterize_3dgs(**bad)
    bad = dict(sc, colours=sc["colours"].float())
    with pytest.raises(KernelInputError, match="dtype"):
        rasterize_3dgs(**bad)
    bad = dict(sc, radii=-sc["radii"])
    with pytest.raises(KernelInputError, match="radii"):
        rasterize_3dgs(**bad)
    with pytest.raises(KernelInputError, match="width"):
        rasterize_3dgs(**dict(sc, width=0))


@pytest.mark.parametrize("backend", BACKENDS)
def test_ndc_gradient_conversion(backend):
    """means2d_grad_to_ndc(dL/dpixel) == dL/dndc with pixel = ((ndc + 1) W - 1) / 2 (3DGS)."""
    sc = screen_scene(24, 16, 30, seed=4)
    W, H = sc["width"], sc["height"]
    scale = torch.tensor([W, H], dtype=torch.float64)
    ndc = ((2 * sc["means2d"] + 1) / scale - 1).requires_grad_(True)
    pix = ((ndc + 1) * scale - 1) / 2
    pix.retain_grad()
    out = rasterize_3dgs(**dict(sc, means2d=pix), backend=backend)
    w = torch.rand(out.color.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    (w * out.color).sum().backward()
    assert ndc.grad.abs().max() > 0
    torch.testing.assert_close(means2d_grad_to_ndc(pix.grad, W, H), ndc.grad, rtol=1e-12, atol=1e-15)


def test_with_projection_cpp_matches_reference():
    """project_gaussians -> rasterize_3dgs: gradients w.r.t. the 3D parameters agree."""
    from kernel_scenes import random_camera

    W, H, n = 40, 30, 60
    V, K = random_camera(W, H, seed=3)
    g = torch.Generator().manual_seed(8)
    # Points in front of the camera: sample in camera space, map to world.
    z = 2.5 + 2.0 * torch.rand(n, generator=g, dtype=torch.float64)
    px = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([W, H], dtype=torch.float64)
    Xc = torch.stack([(px[:, 0] - K[0, 2]) * z / K[0, 0], (px[:, 1] - K[1, 2]) * z / K[1, 1], z], -1)
    base = dict(means=(Xc - V[:3, 3]) @ V[:3, :3], quats=torch.randn(n, 4, generator=g, dtype=torch.float64),
                scales=(0.5 + 2.5 * torch.rand(n, 3, generator=g, dtype=torch.float64)) * z[:, None] / K[0, 0],
                opac=0.1 + 0.85 * torch.rand(n, generator=g, dtype=torch.float64))
    colours = torch.rand(n, 3, generator=g, dtype=torch.float64)
    grads = {}
    for backend in BACKENDS:
        p = {k: v.clone().requires_grad_(True) for k, v in base.items()}
        proj = project_gaussians(p["means"], p["quats"], p["scales"], p["opac"], V, K, W, H)
        out = rasterize_3dgs(proj.means2d, proj.conics, proj.opacities, colours, proj.depths, proj.radii,
                             proj.valid, W, H, background=torch.ones(3, dtype=torch.float64), backend=backend)
        wts = torch.rand(out.color.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        ((wts * out.color).sum() + out.depth_sum.sum()).backward()
        grads[backend] = {k: v.grad for k, v in p.items()}
    assert int(proj.valid.sum()) > 40
    for k in base:
        assert grads["torch"][k].abs().max() > 0, k
        assert_rel(grads["cpp"][k], grads["torch"][k], 1e-10, f"grad {k}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cpp_backward_row_skipping_is_exact(dtype):
    """The forward's per-pair row mask (pair_rows) lets the backward skip the rows and pairs where
    nothing was blended: the gradients are bitwise those of evaluating every row, the mask marks
    exactly the Gaussians blended somewhere, only rows the Gaussian's box reaches, and it skips
    whole pairs and single rows behind saturated pixels."""
    from dpges.kernels._build import EXTENSIONS, load_extension

    ext = load_extension("dpges_raster3dgs", EXTENSIONS["dpges_raster3dgs"])
    W, H = 50, 40
    sc = saturating_scene(W, H, 300, seed=3, dtype=dtype)
    args = [sc[k].contiguous() for k in ("means2d", "conics", "opacities", "colours", "depths", "radii")]
    outs = ext.forward(*args, sc["valid"], W, H)
    t_final, last, n_pixels, binning, rows = outs[2], outs[3], outs[5], outs[6:10], outs[10]
    g = torch.Generator().manual_seed(0)
    gs = [torch.randn(s, generator=g, dtype=dtype) for s in ((H, W, 3), (H, W), (H, W))]
    full = ext.backward(*args, W, H, t_final, last, *binning, *gs)
    skip = ext.backward(*args, W, H, t_final, last, *binning, *gs, rows)
    for a, b in zip(full, skip):
        assert torch.equal(a.view(torch.uint8), b.view(torch.uint8))
    g_off, g_slots = binning[2].tolist(), binning[3]
    blended = torch.tensor([bool((rows[g_slots[g_off[i]:g_off[i + 1]]] != 0).any()) for i in range(len(g_off) - 1)])
    assert torch.equal(blended, n_pixels > 0)
    # Set bits lie in rows whose pixel centres are within the Gaussian's radius; some pairs keep
    # none, and some blended pairs skip such rows (occluded there).
    t_off, t_ids = binning[0].tolist(), binning[1].tolist()
    my, rad = sc["means2d"][:, 1].double().tolist(), sc["radii"].double().tolist()
    tiles_x = (W + 15) // 16
    partial = 0
    for t in range(len(t_off) - 1):
        ty0 = (t // tiles_x) * 16
        for k in range(t_off[t], t_off[t + 1]):
            g = t_ids[k]
            near = [r for r in range(16) if ty0 + r < H and abs(ty0 + r + 0.5 - my[g]) <= rad[g] + 1e-3]
            span = sum(1 << r for r in near)
            m = int(rows[k])
            assert m & ~span == 0, (t, k)
            partial += int(m != 0 and m != span)
    assert bool((rows == 0).any()) and partial > 0
