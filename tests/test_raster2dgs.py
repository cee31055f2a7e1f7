"""Tests of the sorted 2DGS rasterizer (dpges.kernels.raster2dgs) and depth_to_normal.

Oracles: finite differences (gradcheck, float64, on scenes that are provably away from the
model's discontinuities), an independent per-pixel Python loop, analytic cases, and the
reference vs the compiled kernel.
"""

from __future__ import annotations

import math

import pytest
import torch

from dpges.kernels.geometry import depth_to_normal, depth_to_points
from dpges.kernels.projection import project_surfels
from dpges.kernels.raster2dgs import (
    CUTOFF,
    FAR,
    MAX_ALPHA,
    MEDIAN_T,
    MIN_ALPHA,
    MIN_TRANS,
    NEAR,
    _fragments,
    _half_extents,
    rasterize_2dgs,
)
from dpges.kernels.validate import KernelInputError
from kernel_scenes import random_camera, random_surfels

BACKENDS = ["torch", "cpp"]
DIFF_OUTPUTS = ["color", "alpha", "depth_sum", "depth_expected", "depth_median", "normal", "distortion"]
GRAD_INPUTS = ["transmats", "colours", "opacities", "means2d", "normals", "background"]


def make_scene(width, height, n, seed, dtype=torch.float64, sigma_px=(0.3, 3.0), opacity=(0.1, 0.95),
               max_tilt_deg=50.0, background=(0.2, 0.3, 0.4)):
    """Random surfels projected with cutoff 3.0; returns rasterize_2dgs keyword arguments."""
    V, K = random_camera(width, height, seed=seed)
    sp = random_surfels(n, V, K, width, height, seed=seed, sigma_px=sigma_px, max_tilt_deg=max_tilt_deg)
    proj = project_surfels(sp.means, sp.quats, sp.scales, V, K, width, height, cutoff=CUTOFF)
    g = torch.Generator().manual_seed(seed + 12345)
    op = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    kw = dict(
        transmats=proj.transmats.detach(),
        colours=torch.rand(n, 3, generator=g, dtype=torch.float64),
        opacities=op,
        depths=proj.depths.detach(),
        means2d=proj.means2d.detach(),
        radii=proj.radii,
        normals=proj.normals.detach(),
        valid=proj.valid,
        width=width,
        height=height,
        background=torch.tensor(background, dtype=torch.float64),
    )
    return {k: (v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in kw.items()}


def with_grad(kw, sink=False):
    """Fresh leaf copies (requires_grad on the differentiable inputs), plus an optional sink."""
    out = {k: (v.detach().clone().requires_grad_(k in GRAD_INPUTS) if torch.is_tensor(v) else v) for k, v in kw.items()}
    if sink:
        out["means2d_grad_sink"] = torch.zeros(kw["transmats"].shape[0], 2, dtype=kw["transmats"].dtype,
                                               requires_grad=True)
    return out


def random_weights(out, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(getattr(out, k).shape, generator=g, dtype=torch.float64).to(getattr(out, k).dtype)
            for k in DIFF_OUTPUTS}


def loss_of(out, weights, mask=None):
    total = 0
    for k, wt in weights.items():
        t = getattr(out, k)
        if mask is not None:
            wt = wt * (mask if t.dim() == 2 else mask[..., None])
        total = total + (t * wt).sum()
    return total


def run(kw, backend, weights=None, sink=False, mask=None):
    """Render, backprop a random linear loss of every output; return (out, grads dict)."""
    args = with_grad(kw, sink)
    out = rasterize_2dgs(**args, backend=backend)
    weights = weights or random_weights(out)
    loss_of(out, weights, mask).backward()
    grads = {k: args[k].grad for k in GRAD_INPUTS}
    if sink:
        grads["sink"] = args["means2d_grad_sink"].grad
    return out, grads


def scene_margins(kw, near=NEAR, cutoff=CUTOFF):
    """Distances (float64) of a scene from every discontinuity of the model:
    box edges vs pixel centres, alpha = 1/255, o G = 0.99, rho3 = rho2, z = near,
    T_next = 1e-4 (early termination), T = 0.5 (median), and p2 = 0 (relative)."""
    k64 = {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in kw.items()}
    w, h = k64["width"], k64["height"]
    half = _half_extents(k64["radii"], cutoff)
    v = k64["valid"]
    m = k64["means2d"][v]
    edges = torch.cat([m - half[v] - 0.5, m + half[v] - 0.5]).flatten()
    box = float((edges - edges.round()).abs().min()) if edges.numel() else math.inf
    fr = _fragments(k64["transmats"], k64["opacities"], k64["means2d"], k64["depths"], half, v, w, h, near)
    mn = lambda t: float(t.min()) if t.numel() else math.inf  # noqa: E731
    live = fr["z"] > near - 0.1
    res = dict(
        box=box,
        min_alpha=mn((fr["oG"][live] / MIN_ALPHA).log().abs()),
        max_alpha=mn((fr["oG"][live] / MAX_ALPHA).log().abs()),
        branch=mn(((fr["rho3"] - fr["rho2"]).abs() / (1 + fr["rho2"]))[live]),
        near=mn((fr["z"] - near).abs()),
    )
    # Transmittance thresholds along every pixel's fragment chain (sequential, float64).
    sel = fr["frag"]
    pix, al = fr["pix"][sel].tolist(), fr["alpha"][sel].detach().tolist()
    t_m, med_m, cur, T = math.inf, math.inf, None, 1.0
    for p, a in zip(pix, al):
        if p != cur:
            cur, T = p, 1.0
        if T < MIN_TRANS:
            continue
        tn = T * (1 - a)
        t_m = min(t_m, abs(math.log(tn / MIN_TRANS)))
        med_m = min(med_m, abs(T - MEDIAN_T))
        T = tn
    res.update(trans=t_m, median=med_m)
    return res, fr


def find_smooth_scene(width, height, n, band, seeds=range(200), need_lowpass=True, **kw):
    """The first seeded scene whose margins all exceed ``band`` (and that uses both branches)."""
    for seed in seeds:
        sc = make_scene(width, height, n, seed, **kw)
        mg, fr = scene_margins(sc)
        sel = fr["frag"]
        branches = bool(fr["use3d"][sel].any()) and (not need_lowpass or bool((~fr["use3d"][sel]).any()))
        if min(mg.values()) > band and branches and int(sel.sum()) > 0:
            return sc
    raise AssertionError("no scene away from the discontinuities found; widen the seed range")


# ---------------------------------------------------------------------------------------------
# Finite differences
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck(backend):
    sc = find_smooth_scene(8, 8, 4, band=2e-3, sigma_px=(0.25, 2.5))
    n = sc["transmats"].shape[0]
    fixed = {k: sc[k] for k in ("depths", "radii", "valid", "width", "height")}

    def fn(transmats, colours, opacities, means2d, normals, background, sink):
        out = rasterize_2dgs(transmats, colours, opacities, means2d=means2d, normals=normals, background=background,
                             means2d_grad_sink=sink, backend=backend, **fixed)
        return tuple(getattr(out, k) for k in DIFF_OUTPUTS)

    inputs = tuple(sc[k].clone().requires_grad_(True) for k in GRAD_INPUTS) + (
        torch.zeros(n, 2, dtype=torch.float64, requires_grad=True),)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-7, atol=1e-5, rtol=1e-4)


# ---------------------------------------------------------------------------------------------
# Independent brute force
# ---------------------------------------------------------------------------------------------


def brute_force(kw, near=NEAR, far=FAR, cutoff=CUTOFF):
    """Per-pixel loop over all primitives in plain Python floats, written from the 2DGS rules."""
    M = kw["transmats"].tolist()
    col, op, dep = kw["colours"].tolist(), kw["opacities"].tolist(), kw["depths"].tolist()
    mu, rad, nrm, val = kw["means2d"].tolist(), kw["radii"].tolist(), kw["normals"].tolist(), kw["valid"].tolist()
    bg = kw["background"].tolist()
    W, H = kw["width"], kw["height"]
    n = len(M)
    order = sorted(range(n), key=lambda i: (dep[i], i))
    fl = cutoff / math.sqrt(2.0)
    res = {k: [[None] * W for _ in range(H)] for k in ("color", "alpha", "depth_sum", "depth_median", "normal",
                                                         "distortion", "n_contrib")}
    for j in range(H):
        for i in range(W):
            x, y = i + 0.5, j + 0.5
            T, frags = 1.0, []  # (w, z, g)
            median = 0.0
            for g in order:
                if not val[g] or abs(x - mu[g][0]) > max(rad[g][0], fl) or abs(y - mu[g][1]) > max(rad[g][1], fl):
                    continue
                Tu, Tv, Tw = M[g]
                k = [x * Tw[c] - Tu[c] for c in range(3)]
                l_ = [y * Tw[c] - Tv[c] for c in range(3)]
                p = [k[1] * l_[2] - k[2] * l_[1], k[2] * l_[0] - k[0] * l_[2], k[0] * l_[1] - k[1] * l_[0]]
                if p[2] == 0:
                    continue
                u, v = p[0] / p[2], p[1] / p[2]
                r3 = u * u + v * v
                r2 = 2 * ((x - mu[g][0]) ** 2 + (y - mu[g][1]) ** 2)
                z = u * Tw[0] + v * Tw[1] + Tw[2] if r3 <= r2 else Tw[2]
                if z < near:
                    continue
                a = min(0.99, op[g] * math.exp(-0.5 * min(r3, r2)))
                if a < 1 / 255:
                    continue
                if T * (1 - a) < 1e-4:
                    break
                if T > 0.5:
                    median = z
                frags.append((a * T, z, g))
                T *= 1 - a
            mz = [far / (far - near) * (1 - near / z) for _, z, _ in frags]
            dist = sum(frags[a][0] * frags[b][0] * (mz[a] - mz[b]) ** 2 for a in range(len(frags)) for b in range(a))
            res["color"][j][i] = [sum(w * col[g][c] for w, _, g in frags) + T * bg[c] for c in range(3)]
            res["normal"][j][i] = [sum(w * nrm[g][c] for w, _, g in frags) for c in range(3)]
            res["alpha"][j][i] = 1 - T
            res["depth_sum"][j][i] = sum(w * z for w, z, _ in frags)
            res["depth_median"][j][i] = median
            res["distortion"][j][i] = dist
            res["n_contrib"][j][i] = len(frags)
    return {k: torch.tensor(v, dtype=torch.float64) for k, v in res.items()}


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_brute_force(backend):
    sc = make_scene(14, 11, 12, seed=3, sigma_px=(0.3, 3.0), opacity=(0.3, 0.99))
    # Two nearly opaque, large camera-facing discs make early termination and the median happen.
    bf = brute_force(sc)
    out = rasterize_2dgs(**sc, backend=backend)
    assert int(out.n_contrib.max()) >= 3
    for k, ref in bf.items():
        got = getattr(out, k).double()
        assert torch.allclose(got, ref, rtol=0, atol=1e-11), (k, float((got - ref).abs().max()))
    exp = torch.where(bf["alpha"] > 0, bf["depth_sum"] / bf["alpha"].clamp(min=1e-300), torch.zeros(()))
    assert torch.allclose(out.depth_expected, exp, atol=1e-11)


def _stack(n_layers, opacity, depths, width=9, height=9, colours=None, offsets=None, tilt=0.0):
    """``n_layers`` large discs centred on the image (plus ``offsets`` (n,2) in pixels), at the
    given depths, camera-facing or tilted by ``tilt`` radians about alternating axes."""
    f = 10.0
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]], dtype=torch.float64)
    V = torch.eye(4, dtype=torch.float64)
    z = torch.tensor(depths, dtype=torch.float64)
    off = torch.zeros(n_layers, 2, dtype=torch.float64) if offsets is None else torch.as_tensor(offsets).double()
    means = torch.stack([off[:, 0] * z / f, off[:, 1] * z / f, z], -1)
    c, sn = math.cos(tilt / 2), math.sin(tilt / 2)
    quats = torch.tensor([[c, sn, 0, 0] if i % 2 else [c, 0, sn, 0] for i in range(n_layers)], dtype=torch.float64)
    scales = (z * 20.0 / f)[:, None].expand(n_layers, 2).contiguous()  # 20 px unit radius: G ~ 1 in the middle
    proj = project_surfels(means, quats, scales, V, K, width, height, cutoff=CUTOFF)
    cols = colours if colours is not None else torch.rand(n_layers, 3, generator=torch.Generator().manual_seed(0),
                                                          dtype=torch.float64)
    kw = dict(transmats=proj.transmats, colours=cols, opacities=torch.full((n_layers,), opacity, dtype=torch.float64),
              depths=proj.depths, means2d=proj.means2d, radii=proj.radii, normals=proj.normals, valid=proj.valid,
              width=width, height=height, background=torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64))
    return kw, V, K


@pytest.mark.parametrize("backend", BACKENDS)
def test_early_termination_and_median(backend):
    # Opacity 0.95 at G ~ 1: T = 0.05, 0.0025, 1.25e-4, then 6.25e-6 < 1e-4 -> the 4th is not blended.
    kw, _, _ = _stack(5, 0.95, [2.0, 2.5, 3.0, 3.5, 4.0])
    out = rasterize_2dgs(**kw, backend=backend)
    c = (4, 4)  # pixel centre (4.5, 4.5) = the disc centre: G = 1 exactly
    assert int(out.n_contrib[c]) == 3
    assert math.isclose(float(out.alpha[c]), 1 - 0.05**3, rel_tol=0, abs_tol=1e-12)
    # Median: the first fragment already takes T from 1 to 0.05 <= 0.5.
    assert math.isclose(float(out.depth_median[c]), 2.0, abs_tol=1e-12)
    w = torch.tensor([0.95, 0.05 * 0.95, 0.05**2 * 0.95], dtype=torch.float64)
    col = (w[:, None] * kw["colours"][:3]).sum(0) + 0.05**3 * kw["background"]
    assert torch.allclose(out.color[c], col, atol=1e-12)
    zs = torch.tensor([2.0, 2.5, 3.0], dtype=torch.float64)
    assert math.isclose(float(out.depth_expected[c]), float((w * zs).sum() / w.sum()), abs_tol=1e-12)
    m = FAR / (FAR - NEAR) * (1 - NEAR / zs)
    d = sum(w[a] * w[b] * (m[a] - m[b]) ** 2 for a in range(3) for b in range(a))
    assert math.isclose(float(out.distortion[c]), float(d), rel_tol=1e-9)  # running-sum form cancels
    assert torch.allclose(out.normal[c], torch.tensor([0.0, 0.0, -float(w.sum())], dtype=torch.float64), atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_with_early_termination(backend):
    """Finite differences where pixels terminate early (the 4th/5th layers are not blended)."""
    offs = [[0.31, -0.23], [-0.17, 0.29], [0.11, 0.37], [-0.33, -0.13], [0.21, 0.07]]
    sc, _, _ = _stack(5, 0.95, [2.0, 2.4, 2.9, 3.3, 3.8], offsets=offs, tilt=0.3)
    mg, _ = scene_margins(sc)
    assert min(mg.values()) > 1e-3, mg
    out = rasterize_2dgs(**sc, backend=backend)
    assert int(out.n_contrib.max()) < 5 and int(out.n_contrib.min()) >= 3
    fixed = {k: sc[k] for k in ("depths", "radii", "valid", "width", "height")}

    def fn(transmats, colours, opacities, means2d, normals, background):
        o = rasterize_2dgs(transmats, colours, opacities, means2d=means2d, normals=normals, background=background,
                           backend=backend, **fixed)
        return tuple(getattr(o, k) for k in DIFF_OUTPUTS)

    inputs = tuple(sc[k].clone().requires_grad_(True) for k in GRAD_INPUTS)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-7, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_median_is_where_T_crosses_half(backend):
    # Opacity 0.3: T = 0.7, 0.49 -> the 2nd fragment takes T to <= 0.5, so median = its depth.
    kw, _, _ = _stack(4, 0.3, [2.0, 2.5, 3.0, 3.5])
    out = rasterize_2dgs(**kw, backend=backend)
    assert math.isclose(float(out.depth_median[4, 4]), 2.5, abs_tol=1e-12)
    assert int(out.n_contrib[4, 4]) == 4


# ---------------------------------------------------------------------------------------------
# Compiled kernel vs reference
# ---------------------------------------------------------------------------------------------


def test_cpp_matches_reference_float64():
    sc = make_scene(40, 36, 300, seed=7, sigma_px=(0.25, 4.0), opacity=(0.05, 0.99), max_tilt_deg=75)
    ref, gref = run(sc, "torch", sink=True)
    out, gout = run(sc, "cpp", sink=True)
    assert float(ref.n_contrib.float().mean()) > 5  # a dense scene: many fragments per pixel
    for k in DIFF_OUTPUTS + ["n_contrib", "max_weight", "n_pixels"]:
        a, b = getattr(ref, k).detach().double(), getattr(out, k).detach().double()
        scale = max(1.0, float(a.detach().abs().max()))
        assert float((a - b).abs().max()) <= 1e-10 * scale, (k, float((a - b).abs().max()))
    for k in gref:
        a, b = gref[k], gout[k]
        scale = max(1.0, float(a.detach().abs().max()))
        assert float((a - b).abs().max()) <= 1e-10 * scale, (k, float((a - b).abs().max()), scale)


def _band_mask(sc, band=1e-3):
    """(H,W) bool: pixels with no pair within ``band`` of a discrete decision (float64 values)."""
    k64 = {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in sc.items()}
    w, h = sc["width"], sc["height"]
    half = _half_extents(k64["radii"], CUTOFF)
    fr = _fragments(k64["transmats"], k64["opacities"], k64["means2d"], k64["depths"], half, k64["valid"], w, h,
                    NEAR)
    bad = ((fr["oG"] / MIN_ALPHA).log().abs() < band) | ((fr["oG"] / MAX_ALPHA).log().abs() < band)
    bad |= (fr["rho3"] - fr["rho2"]).abs() / (1 + fr["rho2"]) < band
    bad |= (fr["z"] - NEAR).abs() < band
    px = fr["x"] - k64["means2d"][fr["pid"], 0]
    py = fr["y"] - k64["means2d"][fr["pid"], 1]
    bad |= ((px.abs() - half[fr["pid"], 0]).abs() < band) | ((py.abs() - half[fr["pid"], 1]).abs() < band)
    mask = torch.ones(h * w, dtype=torch.bool)
    mask[fr["pix"][bad]] = False
    # Transmittance thresholds (early termination, median) along each chain.
    sel = fr["frag"]
    T, cur = 1.0, None
    for p, a in zip(fr["pix"][sel].tolist(), fr["alpha"][sel].tolist()):
        if p != cur:
            cur, T = p, 1.0
        tn = T * (1 - a)
        if T >= MIN_TRANS and (abs(math.log(tn / MIN_TRANS)) < 10 * band or abs(T - MEDIAN_T) < band):
            mask[p] = False
        T = tn
    return mask.reshape(h, w)


def test_cpp_matches_reference_float32():
    sc = make_scene(48, 40, 400, seed=11, dtype=torch.float32, sigma_px=(0.25, 4.0), opacity=(0.05, 0.99),
                    max_tilt_deg=70)
    mask = _band_mask(sc)
    assert float(mask.float().mean()) > 0.8  # the band test leaves most of the image
    sc64 = {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in sc.items()}
    ref, gref = run(sc64, "torch", mask=mask.double())
    weights = random_weights(ref)
    w32 = {k: v.float() for k, v in weights.items()}
    for backend in BACKENDS:
        out, gout = run(sc, backend, weights=w32, mask=mask.float())
        # Documented float32 tolerance: 2e-5 of the output's scale on the pixels away from the
        # bands (measured: <= 3.1e-6 for both backends on this scene).
        for k in DIFF_OUTPUTS:
            a, b = getattr(ref, k).detach()[mask], getattr(out, k).detach().double()[mask]
            scale = max(1.0, float(a.detach().abs().max()))
            assert float((a - b).abs().max()) <= 2e-5 * scale, (backend, k, float((a - b).abs().max()))
        assert torch.equal(ref.n_contrib[mask], out.n_contrib[mask])
        # Gradients: relative L2 error per input (the ray-splat chain cancels, so max-abs is
        # noisy); tolerance 2e-5, measured <= 2.7e-6.
        for k in gref:
            a, b = gref[k], gout[k].double()
            rel = float((a - b).norm() / a.norm().clamp(min=1e-30))
            assert rel <= 2e-5, (backend, k, rel)


# ---------------------------------------------------------------------------------------------
# Invariances and edge cases
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_permutation_invariance(backend):
    sc = make_scene(20, 20, 60, seed=5)
    perm = torch.randperm(60, generator=torch.Generator().manual_seed(1))
    scp = {k: (v[perm] if torch.is_tensor(v) and v.dim() > 0 and v.shape[0] == 60 else v) for k, v in sc.items()}
    out, g = run(sc, backend)
    outp, gp = run(scp, backend, weights=random_weights(out))
    for k in DIFF_OUTPUTS + ["n_contrib"]:
        assert torch.equal(getattr(out, k), getattr(outp, k)), k
    for k in ("max_weight", "n_pixels"):
        assert torch.equal(getattr(out, k)[perm], getattr(outp, k)), k
    for k in GRAD_INPUTS:
        if k == "background":
            assert torch.allclose(g[k], gp[k], rtol=0, atol=1e-13)
        else:
            assert torch.allclose(g[k][perm], gp[k], rtol=0, atol=1e-13), k


def test_tiling_independence():
    """Shifting the principal point by 5 px shifts the image by 5 px (tiles fall elsewhere)."""
    w, h, n = 40, 40, 80
    V, K = random_camera(w, h, seed=2)
    sp = random_surfels(n, V, K, w, h, seed=2, sigma_px=(0.3, 3.0))
    op = torch.linspace(0.2, 0.9, n, dtype=torch.float64)
    col = torch.rand(n, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    imgs = []
    for shift in (0.0, 5.0):
        K2 = K.clone()
        K2[0, 2] += shift
        K2[1, 2] += shift
        pr = project_surfels(sp.means, sp.quats, sp.scales, V, K2, w + 5, h + 5, cutoff=CUTOFF)
        out = rasterize_2dgs(pr.transmats, col, op, pr.depths, pr.means2d, pr.radii, pr.normals, pr.valid, w + 5,
                             h + 5, background=torch.zeros(3, dtype=torch.float64), backend="cpp")
        imgs.append(out)
    for k in ("color", "depth_median", "distortion", "normal"):
        a, b = getattr(imgs[0], k)[:h, :w], getattr(imgs[1], k)[5:, 5:]
        assert torch.allclose(a, b, rtol=0, atol=1e-9), (k, float((a - b).abs().max()))
    assert torch.equal(imgs[0].n_contrib[:h, :w], imgs[1].n_contrib[5:, 5:])


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_scene_is_background(backend):
    sc = make_scene(12, 10, 5, seed=0)
    bg = sc["background"]
    empty = {k: (v[:0] if torch.is_tensor(v) and v.dim() > 0 and v.shape[0] == 5 else v) for k, v in sc.items()}
    none_valid = dict(sc, valid=torch.zeros(5, dtype=torch.bool))
    for case in (empty, none_valid):
        args = with_grad(case)
        out = rasterize_2dgs(**args, backend=backend)
        assert torch.equal(out.color, bg.expand(10, 12, 3))
        assert torch.equal(out.alpha, torch.zeros(10, 12, dtype=torch.float64))
        for k in ("depth_sum", "depth_expected", "depth_median", "distortion"):
            assert torch.equal(getattr(out, k), torch.zeros(10, 12, dtype=torch.float64)), k
        assert int(out.n_contrib.sum()) == 0
        out.color.sum().backward()
        assert torch.equal(args["background"].grad, torch.full((3,), 120.0, dtype=torch.float64))
        assert float(args["transmats"].grad.abs().sum()) == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_behind_camera_is_ignored(backend):
    kw, V, K = _stack(1, 0.8, [3.0])
    base = rasterize_2dgs(**kw, backend=backend)
    # A camera-facing disc behind the camera, forced valid with a box over the whole image: every
    # ray-splat depth is negative (< near), so it must not change anything.
    M = K @ torch.tensor([[0.5, 0, 0.0], [0, 0.5, 0.0], [0, 0, -2.0]], dtype=torch.float64)
    bad = dict(kw)
    bad["transmats"] = torch.cat([kw["transmats"], M[None]])
    bad["colours"] = torch.cat([kw["colours"], torch.ones(1, 3, dtype=torch.float64)])
    bad["opacities"] = torch.cat([kw["opacities"], torch.ones(1, dtype=torch.float64) * 0.9])
    bad["depths"] = torch.cat([kw["depths"], torch.tensor([-2.0], dtype=torch.float64)])
    bad["means2d"] = torch.cat([kw["means2d"], torch.tensor([[4.5, 4.5]], dtype=torch.float64)])
    bad["radii"] = torch.cat([kw["radii"], torch.tensor([[100.0, 100.0]], dtype=torch.float64)])
    bad["normals"] = torch.cat([kw["normals"], torch.tensor([[0, 0, -1.0]], dtype=torch.float64)])
    bad["valid"] = torch.cat([kw["valid"], torch.tensor([True])])
    out = rasterize_2dgs(**bad, backend=backend)
    for k in DIFF_OUTPUTS:
        assert torch.equal(getattr(out, k), getattr(base, k)), k
    # And project_surfels itself marks a surfel behind the camera invalid.
    pr = project_surfels(torch.tensor([[0.0, 0.0, -2.0]], dtype=torch.float64),
                         torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
                         torch.tensor([[1.0, 1.0]], dtype=torch.float64), V, K, 9, 9, cutoff=CUTOFF)
    assert not bool(pr.valid[0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_input_is_a_clear_error(backend):
    sc = make_scene(8, 8, 4, seed=0)
    bad = dict(sc, opacities=sc["opacities"].clone())
    bad["opacities"][1] = float("nan")
    with pytest.raises(KernelInputError, match="opacities"):
        rasterize_2dgs(**bad, backend=backend)
    bad = dict(sc, transmats=sc["transmats"].clone())
    bad["transmats"][0, 1, 2] = float("inf")
    with pytest.raises(KernelInputError, match="transmats"):
        rasterize_2dgs(**bad, backend=backend)
    with pytest.raises(KernelInputError, match="colours"):
        rasterize_2dgs(**dict(sc, colours=sc["colours"][:, :2]), backend=backend)
    with pytest.raises(KernelInputError, match="valid"):
        rasterize_2dgs(**dict(sc, valid=sc["valid"].float()), backend=backend)
    with pytest.raises(KernelInputError, match="dtype"):
        rasterize_2dgs(**dict(sc, colours=sc["colours"].float()), backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_grad_sink_is_screen_translation(backend):
    """sink.grad = (W/2 (z dL/dM02 + dL/dmx), H/2 (z dL/dM12 + dL/dmy)), and it is the derivative of
    the loss under a screen translation of each primitive (finite difference on one primitive)."""
    sc = find_smooth_scene(10, 9, 5, band=1e-3, seeds=range(300))
    out, g = run(sc, backend, sink=True)
    w, h = sc["width"], sc["height"]
    z = sc["transmats"][:, 2, 2]
    want = torch.stack([0.5 * w * (z * g["transmats"][:, 0, 2] + g["means2d"][:, 0]),
                        0.5 * h * (z * g["transmats"][:, 1, 2] + g["means2d"][:, 1])], -1)
    assert torch.allclose(g["sink"], want, rtol=1e-12, atol=1e-12)
    assert float(g["sink"].abs().max()) > 0
    # Finite difference: translate primitive i by (dx, 0) pixels at fixed depth.
    weights = random_weights(out)
    i = int(torch.argmax(g["sink"].abs().sum(-1)))
    eps = 1e-6

    def loss_at(dx):
        s2 = dict(sc, transmats=sc["transmats"].clone(), means2d=sc["means2d"].clone())
        s2["transmats"][i, 0, 2] += z[i] * dx
        s2["means2d"][i, 0] += dx
        return float(loss_of(rasterize_2dgs(**s2, backend=backend), weights))

    fd = (loss_at(eps) - loss_at(-eps)) / (2 * eps)
    assert math.isclose(fd, float(g["sink"][i, 0]) * 2.0 / w, rel_tol=1e-5, abs_tol=1e-7)


def test_per_primitive_statistics():
    sc = make_scene(20, 16, 30, seed=4)
    out = rasterize_2dgs(**sc, backend="torch")
    fr = _fragments(sc["transmats"], sc["opacities"], sc["means2d"], sc["depths"], _half_extents(sc["radii"], CUTOFF),
                    sc["valid"], 20, 16, NEAR)
    # n_pixels sums to the total number of blended fragments; invalid primitives get nothing.
    assert int(out.n_pixels.sum()) == int(out.n_contrib.sum())
    assert bool((out.n_pixels[~sc["valid"]] == 0).all())
    assert bool(((out.max_weight > 0) == (out.n_pixels > 0)).all())
    assert float(out.max_weight.max()) <= MAX_ALPHA
    assert int(out.n_pixels.sum()) <= int(fr["frag"].sum())


# ---------------------------------------------------------------------------------------------
# depth_to_normal
# ---------------------------------------------------------------------------------------------


def test_depth_to_normal_plane_and_rendered_normal():
    w = h = 24
    V, K = random_camera(w, h, seed=1)
    # A large tilted disc through the origin (the camera looks at the origin).
    # A plane through the origin seen at ~35 degrees (no horizon in view).
    campos = -(V[:3, :3].T @ V[:3, 3])
    n_world = campos / campos.norm() + 0.7 * V[0, :3]
    n_world = n_world / n_world.norm()
    a = torch.linalg.cross(n_world, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    a = a / a.norm()
    b = torch.linalg.cross(n_world, a)
    R = torch.stack([a, b, n_world], -1)
    from kernel_scenes import rotmat_to_quat

    q = rotmat_to_quat(R[None])
    pr = project_surfels(torch.zeros(1, 3, dtype=torch.float64), q, torch.tensor([[20.0, 20.0]], dtype=torch.float64),
                         V, K, w, h, cutoff=CUTOFF)
    out = rasterize_2dgs(pr.transmats, torch.ones(1, 3, dtype=torch.float64), torch.tensor([0.9], dtype=torch.float64),
                         pr.depths, pr.means2d, pr.radii, pr.normals, pr.valid, w, h,
                         background=torch.zeros(3, dtype=torch.float64))
    assert bool((out.alpha > 0.8).all())  # one disc covers the whole image
    dn = depth_to_normal(out.depth_expected, V, K)
    inner = dn[1:-1, 1:-1]
    rendered = out.normal / out.alpha[..., None]
    assert torch.allclose(inner, rendered[1:-1, 1:-1], atol=1e-9)
    assert torch.equal(dn[0], torch.zeros(w, 3, dtype=torch.float64))
    # It faces the camera: n . (P - campos) < 0.
    pts = depth_to_points(out.depth_expected, V, K)
    assert bool((((pts - campos) * dn).sum(-1)[1:-1, 1:-1] < 0).all())
    # The points lie on the plane n . P = 0.
    assert float((pts @ n_world).abs().max()) < 1e-9


def test_depth_to_normal_gradient():
    V, K = random_camera(6, 5, seed=0)
    d = (3.0 + 0.2 * torch.rand(5, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
    d.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: depth_to_normal(t, V, K), (d,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cpp_binning_lists_each_tile_front_to_back_stably(dtype):
    """The compiled binning's depth sort (a radix sort on the depth bits) must give every tile the
    order of a stable sort by depth: ties (several primitives at one depth, -0 and +0) in index
    order, negative depths first."""
    from dpges.kernels._build import load_extension
    from dpges.kernels.raster2dgs import _EXT

    ext = load_extension(*_EXT)
    g = torch.Generator().manual_seed(4)
    n, w, h = 900, 70, 50
    means = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([w, h], dtype=torch.float64)
    half = 1.0 + 12.0 * torch.rand(n, 2, generator=g, dtype=torch.float64)
    levels = torch.tensor([-2.5, -0.0, 0.0, 0.7, 0.7000001, 3.0, 1e30], dtype=torch.float64)
    depths = levels[torch.randint(0, len(levels), (n,), generator=g)]
    depths[::7] = torch.rand(len(depths[::7]), generator=g, dtype=torch.float64) * 5
    valid = torch.rand(n, generator=g) < 0.9
    boxes, tile_off, tile_prims, _, _ = ext.bin(means.to(dtype).contiguous(), half.to(dtype).contiguous(),
                                                depths.to(dtype).contiguous(), valid.contiguous(), w, h)
    d = depths.to(dtype).tolist()
    t_off, t_prims = tile_off.tolist(), tile_prims.tolist()
    assert len(t_prims) > 2 * n
    for t in range(len(t_off) - 1):
        lst = t_prims[t_off[t]:t_off[t + 1]]
        assert lst == sorted(lst, key=lambda i: (d[i], i)), t  # -0.0 == 0.0 as keys


def test_cpp_deterministic_across_thread_counts():
    sc = make_scene(40, 40, 200, seed=9, dtype=torch.float32)
    runs = []
    old = torch.get_num_threads()
    try:
        for threads in (1, 2, 2):
            torch.set_num_threads(threads)
            runs.append(run(sc, "cpp", sink=True))
    finally:
        torch.set_num_threads(old)
    (o0, g0) = runs[0]
    for o, g in runs[1:]:
        for k in DIFF_OUTPUTS + ["n_contrib", "max_weight", "n_pixels"]:
            assert torch.equal(getattr(o0, k), getattr(o, k)), k
        for k in g0:
            assert torch.equal(g0[k], g[k]), k


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cpp_backward_row_skipping_is_exact(dtype):
    """The forward's per-pair row mask (pair_rows) lets the backward skip the rows and pairs with
    no blended fragment: the gradients are bitwise those of evaluating every row, the mask marks
    exactly the primitives that were blended somewhere, only rows of the pair's box, and it does
    skip whole pairs and single rows of a scene with early termination."""
    from dpges.kernels._build import EXTENSIONS, load_extension

    ext = load_extension("dpges_raster2dgs", EXTENSIONS["dpges_raster2dgs"])
    W, H = 50, 40  # partial tiles in both directions
    sc = make_scene(W, H, 400, seed=5, dtype=dtype, opacity=(0.5, 0.99))
    half = _half_extents(sc["radii"], CUTOFF).contiguous()
    bins = ext.bin(sc["means2d"].contiguous(), half, sc["depths"].contiguous(), sc["valid"].contiguous(), W, H)
    args = [sc["transmats"].reshape(-1, 9).contiguous()] + [
        sc[k].contiguous() for k in ("colours", "opacities", "means2d", "normals", "background")]
    outs = ext.forward(*args, *bins, W, H, NEAR, FAR)
    n_pixels, saved, rows = outs[8], outs[9:14], outs[14]
    g = torch.Generator().manual_seed(0)
    gs = [torch.randn(s, generator=g, dtype=dtype) for s in ((H, W, 3), (H, W), (H, W), (H, W), (H, W, 3), (H, W))]
    full = ext.backward(*args, *bins, *saved, *gs, W, H, NEAR, FAR)
    skip = ext.backward(*args, *bins, *saved, *gs, W, H, NEAR, FAR, rows)
    for a, b in zip(full, skip):
        assert torch.equal(a.view(torch.uint8), b.view(torch.uint8))
    prim_off, prim_pairs = bins[3].tolist(), bins[4]
    blended = torch.tensor([bool((rows[prim_pairs[prim_off[i]:prim_off[i + 1]].long()] != 0).any())
                            for i in range(len(prim_off) - 1)])
    assert torch.equal(blended, n_pixels > 0)
    # Set bits lie in the rows of the pair's box inside its tile; some pairs keep none, and some
    # blended pairs skip rows of their box (occluded there).
    boxes, tile_off, tile_prims = bins[0].tolist(), bins[1].tolist(), bins[2].tolist()
    tiles_x = (W + 15) // 16
    partial = 0
    for t in range(len(tile_off) - 1):
        ty0 = (t // tiles_x) * 16
        for pos in range(tile_off[t], tile_off[t + 1]):
            _, _, y0, y1 = boxes[tile_prims[pos]]
            span = sum(1 << (r - ty0) for r in range(max(y0, ty0), min(y1, ty0 + 15, H - 1) + 1))
            m = int(rows[pos])
            assert m & ~span == 0, (t, pos)
            partial += int(m != 0 and m != span)
    assert bool((rows == 0).any()) and partial > 0
