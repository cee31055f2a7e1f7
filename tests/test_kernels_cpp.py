"""The compiled C++/OpenMP peel and splat kernels against the PyTorch reference.

Every output and every gradient of the compiled kernels (``_peel_cpp``, ``_splat_cpp``) is
compared with the reference (``surfel_peel_reference``, ``gaussian_splat_reference``) on random
tiny scenes: sizes that are not multiples of the 16-pixel tile, primitives straddling tiles,
K = 1..4, w = 30 and 255, maps on/off, trans_grad on/off, the score output, and degenerate
scenes (empty, all invalid, one primitive covering the image).

* float64: all outputs and gradients agree to ~1e-10 relative (both sides evaluate the same
  formulas; only the summation order and FMA contraction differ).
* float32: pixels in a thin band around a discontinuity of the model (support G = 1/255, clamp
  gate w G = 1, near plane, a depth tie between two fragments, alpha = 1/255) may legitimately
  differ, because one ulp decides there.  As in gsplat's tests, those pixels are found from a
  float64 evaluation, counted (the band must stay small), excluded from the output comparison,
  and given zero upstream gradient, so that they cannot influence the gradient comparison.
  Elsewhere the tolerance is ``F32_RTOL`` relative to the largest magnitude of each tensor.

The first test compiles the extension (~10 s, once per environment; cached afterwards).
"""

from __future__ import annotations

import math

import pytest
import torch

from kernel_scenes import random_scene
from dpges.kernels._build import load_extension
from dpges.kernels.peel import EXT, MIN_G, box_pixel_pairs, pixel_centres, ray_splat, surfel_peel, surfel_peel_reference
from dpges.kernels.projection import project_gaussians, project_surfels
from dpges.kernels.splat import gaussian_splat, gaussian_splat_reference

F64, F32 = torch.float64, torch.float32
#: float64 agreement (relative to each tensor's largest magnitude).
F64_RTOL = 1e-10
#: float32 agreement outside the boundary band (relative to each tensor's largest magnitude;
#: measured worst case 1.7e-6, on alphas/T of the peel).
F32_RTOL = 1e-5
#: Band half-widths (relative) used to find float32 pixels next to a discontinuity.
BAND_REL = 1e-4
#: At most this fraction of pixels may fall into the band (else the test scene is degenerate).
MAX_BAND_FRACTION = 0.05


@pytest.fixture(scope="module")
def ext():
    return load_extension(*EXT)


@pytest.fixture
def one_thread():
    """gradcheck makes hundreds of tiny calls: one thread avoids OpenMP start-up costs (and, on a
    busy machine, waiting for a descheduled second thread at every region end)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _cpp_peel():
    from dpges.kernels._peel_cpp import surfel_peel_cpp

    return surfel_peel_cpp


def _cpp_splat():
    from dpges.kernels._splat_cpp import gaussian_splat_cpp

    return gaussian_splat_cpp


def _leaf(t):
    return t.detach().clone().requires_grad_(True)


def _close(name, a, b, rtol, mask=None):
    """max |a - b| <= rtol * max |a| (+ tiny absolute floor), optionally only where ``mask``."""
    a, b = a.detach(), b.detach()
    assert a.shape == b.shape, (name, a.shape, b.shape)
    if mask is not None:
        a, b = a[mask], b[mask]
    if a.numel() == 0:
        return
    fin = torch.isfinite(a)
    assert torch.equal(fin, torch.isfinite(b)), f"{name}: non-finite entries differ"
    assert torch.equal(a[~fin], b[~fin]), f"{name}: infinities differ"
    a, b = a[fin], b[fin]
    if a.numel() == 0:
        return
    scale = float(a.abs().max())
    err = float((a - b).abs().max())
    tiny = 1e-30 if a.dtype == F64 else 1e-12
    assert err <= rtol * scale + tiny, f"{name}: max abs err {err:.3e} vs scale {scale:.3e} (rtol {rtol:g})"


def _project(sc):
    s, g = sc.surfels, sc.gaussians
    sp = project_surfels(s.means, s.quats, s.scales, sc.viewmat, sc.K, sc.width, sc.height)
    gp = project_gaussians(g.means, g.quats, g.scales, g.opacities, sc.viewmat, sc.K, sc.width, sc.height)
    return sp, gp


# ----------------------------------------------------------------------------------------------
# boundary bands (float32)


def _peel_band(sp, W, H, w, near, rel=BAND_REL):
    """(H,W) bool: pixels with a (surfel, pixel) pair near the support, gate or near-plane
    thresholds, or two fragments with nearly tied depths (evaluated in float64)."""
    M = sp.transmats.detach().to(F64)
    m2 = sp.means2d.detach().to(F64)
    rad = sp.radii.detach().to(F64)
    prim, pix = box_pixel_pairs(m2, rad[:, 0], rad[:, 1], sp.valid, W, H)
    band = torch.zeros(H * W, dtype=torch.bool)
    if prim.numel() == 0:
        return band.reshape(H, W)
    x, y = pixel_centres(pix, W, F64)
    _, _, z, G, p2 = ray_splat(M[prim], x, y)
    ok = (p2 != 0) & torch.isfinite(z) & torch.isfinite(G)
    near_thr = ok & ((((G / MIN_G) - 1).abs() < rel) | ((w * G - 1).abs() < rel) | ((z - near).abs() < rel * near))
    band[pix[near_thr]] = True
    frag = ok & (z >= near) & (G >= MIN_G)
    fz, fp = z[frag], pix[frag]
    o = torch.argsort(fz, stable=True)
    fz, fp = fz[o], fp[o]
    o = torch.argsort(fp, stable=True)
    fz, fp = fz[o], fp[o]
    same = fp[1:] == fp[:-1]
    tie = same & ((fz[1:] - fz[:-1]).abs() < rel * fz[1:].abs())
    band[fp[1:][tie]] = True
    return band.reshape(H, W)


def _splat_band(gp, W, H, rel=BAND_REL):
    """(H,W) bool: pixels where some Gaussian's alpha is within ``rel`` of 1/255 (float64)."""
    m2 = gp.means2d.detach().to(F64)
    r = gp.radii.detach().to(F64)
    prim, pix = box_pixel_pairs(m2, r, r, gp.valid, W, H)
    band = torch.zeros(H * W, dtype=torch.bool)
    if prim.numel():
        x, y = pixel_centres(pix, W, F64)
        dx, dy = x - m2[prim, 0], y - m2[prim, 1]
        c = gp.conics.detach().to(F64)[prim]
        al = gp.opacities.detach().to(F64)[prim] * torch.exp(
            -0.5 * (c[:, 0] * dx * dx + 2 * c[:, 1] * dx * dy + c[:, 2] * dy * dy))
        band[pix[((al / MIN_G) - 1).abs() < rel]] = True
    return band.reshape(H, W)


# ----------------------------------------------------------------------------------------------
# peel


def _run_peel(fn, sp, col, eps, bg, W, H, K, w, maps, weights):
    M, c, n, b = _leaf(sp.transmats), _leaf(col), _leaf(sp.normals), _leaf(bg)
    out = fn(M, c, eps, sp.means2d, sp.radii, sp.valid, W, H, background=b, num_layers=K, w=w, near=0.2,
             normals=n if maps else None, return_maps=maps)
    loss = (out.color * weights["color"]).sum() + (out.trans * weights["trans"]).sum() + \
        (out.alphas * weights["alphas"]).sum()
    if maps:
        loss = loss + (out.depth * weights["depth"]).sum() + (out.normal * weights["normal"]).sum()
    loss.backward()
    grads = dict(transmats=M.grad, colours=c.grad, background=b.grad)
    if maps:
        grads["normals"] = n.grad
    return out, grads


def _peel_weights(H, W, K, dtype, seed, band=None):
    g = torch.Generator().manual_seed(seed)
    wts = dict(color=torch.randn(H, W, 3, generator=g, dtype=F64), trans=torch.randn(H, W, K + 1, generator=g,
               dtype=F64), alphas=torch.randn(H, W, K, generator=g, dtype=F64),
               depth=torch.randn(H, W, generator=g, dtype=F64), normal=torch.randn(H, W, 3, generator=g, dtype=F64))
    for k, v in wts.items():
        if band is not None:
            v[band] = 0
        wts[k] = v.to(dtype)
    return wts


def _compare_peel(ref, cpp, gref, gcpp, rtol, keep=None):
    """``keep``: (H,W) bool of pixels to compare (None: all)."""
    for nm in ("ids", "n_layers"):
        a, b = getattr(ref, nm), getattr(cpp, nm)
        assert a.dtype == b.dtype == torch.int32, nm
        if keep is not None:
            a, b = a[keep], b[keep]
        assert torch.equal(a, b), f"{nm} differ at {int((a != b).sum())} entries"
    for nm in ("color", "trans", "alphas", "depths", "depths_adj", "d_cull", "depth", "normal"):
        a, b = getattr(ref, nm), getattr(cpp, nm)
        if a is None or b is None:
            assert a is None and b is None, nm
            continue
        _close(nm, a, b, rtol, keep)
    assert gref.keys() == gcpp.keys()
    for nm in gref:
        _close("d/d" + nm, gref[nm], gcpp[nm], rtol)


PEEL_CASES = [
    # W, H, surfels, K, w, maps, seed
    (19, 13, 6, 3, 30.0, False, 0),
    (37, 29, 14, 3, 30.0, True, 1),
    (33, 17, 10, 1, 30.0, True, 2),
    (24, 40, 12, 2, 255.0, False, 3),
    (41, 23, 16, 4, 30.0, True, 4),
    (17, 33, 9, 4, 255.0, True, 5),
]


@pytest.mark.parametrize("W,H,ns,K,w,maps,seed", PEEL_CASES)
def test_peel_float64_matches_reference(ext, W, H, ns, K, w, maps, seed):
    sc = random_scene(W, H, ns, 0, seed=seed, dtype=F64, s_sigma_px=(1.5, 4.5))
    sp, _ = _project(sc)
    col = torch.rand(ns, 3, generator=torch.Generator().manual_seed(seed), dtype=F64)
    eps = torch.linspace(0.0, 0.05, ns, dtype=F64)
    band = _peel_band(sp, W, H, w, 0.2, rel=1e-9)
    assert int(band.sum()) == 0  # float64 scenes sit away from every discontinuity
    wts = _peel_weights(H, W, K, F64, seed)
    ref, gref = _run_peel(surfel_peel_reference, sp, col, eps, sc.background, W, H, K, w, maps, wts)
    cpp, gcpp = _run_peel(_cpp_peel(), sp, col, eps, sc.background, W, H, K, w, maps, wts)
    # The scene must exercise layers, opaque cores and tile straddling.
    assert int(ref.n_layers.max()) >= min(K, 2) and bool((ref.alphas == 1).any())
    _compare_peel(ref, cpp, gref, gcpp, F64_RTOL)


@pytest.mark.parametrize("W,H,ns,K,w,maps,seed", PEEL_CASES[:4])
def test_peel_float32_matches_reference_outside_the_band(ext, W, H, ns, K, w, maps, seed):
    sc = random_scene(W, H, ns, 0, seed=seed, dtype=F32, s_sigma_px=(1.5, 4.5))
    sp, _ = _project(sc)
    col = torch.rand(ns, 3, generator=torch.Generator().manual_seed(seed), dtype=F64).to(F32)
    eps = torch.linspace(0.0, 0.05, ns, dtype=F32)
    band = _peel_band(sp, W, H, w, 0.2)
    assert float(band.float().mean()) <= MAX_BAND_FRACTION, int(band.sum())
    wts = _peel_weights(H, W, K, F32, seed, band=band)
    ref, gref = _run_peel(surfel_peel_reference, sp, col, eps, sc.background, W, H, K, w, maps, wts)
    cpp, gcpp = _run_peel(_cpp_peel(), sp, col, eps, sc.background, W, H, K, w, maps, wts)
    _compare_peel(ref, cpp, gref, gcpp, F32_RTOL, keep=~band)


def test_peel_public_dispatch_uses_the_compiled_kernel(ext):
    sc = random_scene(21, 18, 8, 0, seed=7, dtype=F64, s_sigma_px=(1.5, 4.0))
    sp, _ = _project(sc)
    col = torch.rand(8, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    eps = torch.zeros(8, dtype=F64)
    kw = dict(background=sc.background, num_layers=3)
    a = surfel_peel(sp.transmats, col, eps, sp.means2d, sp.radii, sp.valid, 21, 18, backend="cpp", **kw)
    b = surfel_peel(sp.transmats, col, eps, sp.means2d, sp.radii, sp.valid, 21, 18, backend="torch", **kw)
    _close("color", a.color, b.color, F64_RTOL)
    assert torch.equal(a.ids, b.ids)


def test_peel_equal_depth_surfels_are_ordered_by_id(ext):
    """Two coplanar, identical surfels: layers (z, small id) then (z, large id) (METHOD.md §5.3-4)."""
    sc = random_scene(20, 20, 1, 0, seed=3, dtype=F64, s_sigma_px=(3.0, 3.5))
    sp, _ = _project(sc)
    dup = lambda t: torch.cat([t, t, t])  # noqa: E731
    M, m2, rad, val = dup(sp.transmats), dup(sp.means2d), dup(sp.radii), dup(sp.valid)
    col = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], dtype=F64)
    eps = torch.zeros(3, dtype=F64)
    out = _cpp_peel()(M, col, eps, m2, rad, val, 20, 20, background=sc.background, num_layers=2, w=0.5)
    hit = out.n_layers == 2
    assert bool(hit.any())
    assert bool((out.ids[hit][:, 0] == 0).all()) and bool((out.ids[hit][:, 1] == 1).all())
    assert torch.equal(out.depths[hit][:, 0], out.depths[hit][:, 1])


# ----------------------------------------------------------------------------------------------
# splat


def _splat_inputs(W, H, ns, ng, K, seed, dtype, w=30.0):
    sc = random_scene(W, H, ns, ng, seed=seed, dtype=dtype, s_sigma_px=(1.5, 4.5), g_sigma_px=(0.6, 3.0),
                      g_opacity=(0.2, 0.95))
    sp, gp = _project(sc)
    gen = torch.Generator().manual_seed(seed + 100)
    scol = torch.rand(ns, 3, generator=gen, dtype=F64).to(dtype)
    eps = torch.full((ns,), 0.05, dtype=dtype)
    peel = surfel_peel_reference(sp.transmats.detach(), scol, eps, sp.means2d, sp.radii, sp.valid, W, H,
                                 background=sc.background, num_layers=K, w=w)
    gcol = (torch.rand(ng, 3, generator=gen, dtype=F64) * 1.4 - 0.2).to(dtype)  # some negative channels
    return gp, gcol, peel


def _run_splat(fn, gp, gcol, peel, trans_grad, score, weights):
    m2, cn, op, c, tr = _leaf(gp.means2d), _leaf(gp.conics), _leaf(gp.opacities), _leaf(gcol), _leaf(peel.trans)
    out = fn(m2, cn, op, c, gp.depths, gp.radii, gp.valid, tr, peel.depths_adj, peel.d_cull, trans_grad=trans_grad,
             return_score=score)
    ((out.color * weights["color"]).sum() + (out.weight * weights["weight"]).sum()).backward()
    return out, dict(means2d=m2.grad, conics=cn.grad, opacities=op.grad, colours=c.grad, trans=tr.grad)


def _splat_weights(H, W, dtype, seed, band=None):
    g = torch.Generator().manual_seed(seed + 7)
    wts = dict(color=torch.randn(H, W, 3, generator=g, dtype=F64), weight=torch.randn(H, W, generator=g, dtype=F64))
    for k, v in wts.items():
        if band is not None:
            v[band] = 0
        wts[k] = v.to(dtype)
    return wts


def _compare_splat(ref, cpp, gref, gcpp, rtol, trans_grad, score, keep=None):
    _close("color", ref.color, cpp.color, rtol, keep)
    _close("weight", ref.weight, cpp.weight, rtol, keep)
    if score:
        assert ref.score is not None and cpp.score is not None
        if keep is None:
            _close("score", ref.score, cpp.score, rtol)
    else:
        assert ref.score is None and cpp.score is None
    for nm in ("means2d", "conics", "opacities", "colours"):
        _close("d/d" + nm, gref[nm], gcpp[nm], rtol)
    if trans_grad:
        _close("d/dtrans", gref["trans"], gcpp["trans"], rtol)
    else:
        assert gref["trans"] is None and gcpp["trans"] is None


SPLAT_CASES = [
    # W, H, surfels, gaussians, K, trans_grad, score, seed
    (19, 21, 6, 30, 3, True, True, 0),
    (37, 26, 12, 60, 3, False, False, 1),
    (23, 35, 8, 45, 1, True, True, 2),
    (30, 17, 10, 50, 2, True, False, 3),
    (34, 34, 14, 70, 4, True, True, 4),
]


@pytest.mark.parametrize("W,H,ns,ng,K,trans_grad,score,seed", SPLAT_CASES)
def test_splat_float64_matches_reference(ext, W, H, ns, ng, K, trans_grad, score, seed):
    gp, gcol, peel = _splat_inputs(W, H, ns, ng, K, seed, F64)
    assert int(_splat_band(gp, W, H, rel=1e-9).sum()) == 0
    wts = _splat_weights(H, W, F64, seed)
    ref, gref = _run_splat(gaussian_splat_reference, gp, gcol, peel, trans_grad, score, wts)
    cpp, gcpp = _run_splat(_cpp_splat(), gp, gcol, peel, trans_grad, score, wts)
    # The scene must exercise every layer lookup and the cull.
    assert float(ref.weight.detach().max()) > 0.5
    _compare_splat(ref, cpp, gref, gcpp, F64_RTOL, trans_grad, score)
    if trans_grad:
        # the gradient must reach transmittance channels beyond T_0
        assert K == 1 or float(gcpp["trans"][..., 1:].abs().max()) > 0


@pytest.mark.parametrize("W,H,ns,ng,K,trans_grad,score,seed", SPLAT_CASES[:3])
def test_splat_float32_matches_reference_outside_the_band(ext, W, H, ns, ng, K, trans_grad, score, seed):
    gp, gcol, peel = _splat_inputs(W, H, ns, ng, K, seed, F32)
    band = _splat_band(gp, W, H)
    assert float(band.float().mean()) <= MAX_BAND_FRACTION, int(band.sum())
    wts = _splat_weights(H, W, F32, seed, band=band)
    ref, gref = _run_splat(gaussian_splat_reference, gp, gcol, peel, trans_grad, score, wts)
    cpp, gcpp = _run_splat(_cpp_splat(), gp, gcol, peel, trans_grad, score, wts)
    _compare_splat(ref, cpp, gref, gcpp, F32_RTOL, trans_grad, score, keep=~band)
    if score and not bool(band.any()):
        _close("score", ref.score, cpp.score, F32_RTOL)


def test_splat_depth_cull_skips_match_reference(ext):
    """The compiled splat skips tiles, rows and 8-pixel chunks where d_cull hides a Gaussian at
    every pixel.  A d_cull map made of patches (all culled / depths among the Gaussians' / +inf),
    with single-pixel holes, must give the reference's outputs and gradients exactly as before."""
    W, H = 53, 41  # interior tiles and ragged edge tiles
    gp, gcol, peel = _splat_inputs(W, H, 10, 120, 3, 21, F64)
    gen = torch.Generator().manual_seed(3)
    d = gp.depths.detach()
    lo, hi = float(d.min()), float(d.max())
    patch = torch.randint(0, 3, ((H + 5) // 6, (W + 4) // 5), generator=gen)  # 5x6-pixel patches
    patch = patch.repeat_interleave(6, 0).repeat_interleave(5, 1)[:H, :W]
    mid = lo + (hi - lo) * torch.rand(H, W, generator=gen, dtype=F64)
    dc = torch.where(patch == 0, torch.full_like(mid, lo - 1.0), torch.where(patch == 1, mid, torch.full_like(mid, float("inf"))))
    holes = torch.rand(H, W, generator=gen) < 0.03  # lone visible pixels inside culled patches
    dc = torch.where(holes, torch.full_like(dc, float("inf")), dc)
    peel.d_cull = dc
    wts = _splat_weights(H, W, F64, 21)
    ref, gref = _run_splat(gaussian_splat_reference, gp, gcol, peel, True, True, wts)
    cpp, gcpp = _run_splat(_cpp_splat(), gp, gcol, peel, True, True, wts)
    # the pattern must both hide and show Gaussians
    open_px = ref.weight.detach() > 0
    assert 0.2 < float(open_px.float().mean()) < 0.9
    assert bool(open_px[holes & (patch == 0)].any())
    _compare_splat(ref, cpp, gref, gcpp, F64_RTOL, True, True)


def test_splat_backward_with_the_forwards_precompute_is_bit_identical(ext):
    """The forward hands its per-call precompute (entries, row table) to the backward, which then
    skips computing it: the gradients must be the same bits as when the backward recomputes it,
    and a precompute of another binning is refused."""
    W, H = 45, 38
    gp, gcol, peel = _splat_inputs(W, H, 10, 90, 3, 31, F32)
    args = [t.detach().contiguous() for t in (gp.means2d, gp.conics, gp.opacities, gcol)]
    args += [gp.depths.detach().float().contiguous(), gp.radii.detach().float().contiguous(),
             gp.valid.contiguous(), peel.trans.detach().contiguous(), peel.depths_adj.detach().contiguous(),
             peel.d_cull.detach().contiguous()]
    kept = ext.splat_forward(*args, True, True)
    plain = ext.splat_forward(*args, True)  # keep defaults to False: no precompute returned
    for a, b in zip(kept[:7], plain[:7]):
        assert torch.equal(a, b)
    assert kept[7].numel() > 0 and kept[8].numel() > 0 and plain[7].numel() == 0
    g = torch.Generator().manual_seed(5)
    gc, gw = torch.randn(H, W, 3, generator=g), torch.randn(H, W, generator=g)
    binning = kept[3:7]
    with_pre = ext.splat_backward(*args, *binning, gc, gw, True, kept[7], kept[8])
    without = ext.splat_backward(*args, *binning, gc, gw, True)
    assert float(with_pre[0].abs().max()) > 0
    for a, b in zip(with_pre, without):
        assert torch.equal(a, b)
    with pytest.raises(RuntimeError, match="does not belong to this binning"):
        ext.splat_backward(*args, *binning, gc, gw, True, kept[7][:-64], kept[8])


def test_splat_public_dispatch_and_permutation_invariance(ext):
    W, H = 27, 22
    gp, gcol, peel = _splat_inputs(W, H, 8, 40, 3, 11, F64)
    args = (gp.means2d, gp.conics, gp.opacities, gcol, gp.depths, gp.radii, gp.valid, peel.trans, peel.depths_adj,
            peel.d_cull)
    a = gaussian_splat(*args, backend="cpp")
    b = gaussian_splat(*args, backend="torch")
    _close("color", a.color, b.color, F64_RTOL)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(0))
    pargs = tuple(t[perm] for t in args[:7]) + args[7:]
    c = gaussian_splat(*pargs, backend="cpp")
    _close("color (permuted)", a.color, c.color, 1e-13)
    _close("weight (permuted)", a.weight, c.weight, 1e-13)


# ----------------------------------------------------------------------------------------------
# whole pipeline, determinism, degenerate scenes


def test_render_dpges_cpp_matches_torch_with_all_gradients(ext):
    from dpges.kernels.composite import RenderOptions, render_dpges

    sc = random_scene(29, 23, 10, 40, seed=9, dtype=F64, s_sigma_px=(1.5, 4.0), g_sigma_px=(0.6, 2.5))
    outs = {}
    for backend in ("torch", "cpp"):
        s = sc.surfels
        g = sc.gaussians
        leaves = [_leaf(t) for t in (s.means, s.quats, s.scales, s.sh, g.means, g.quats, g.scales, g.opacities, g.sh)]
        from dpges.kernels.composite import GaussianParams, SurfelParams

        sp = SurfelParams(means=leaves[0], quats=leaves[1], scales=leaves[2], sh=leaves[3], eps=s.eps)
        gs = GaussianParams(means=leaves[4], quats=leaves[5], scales=leaves[6], opacities=leaves[7], sh=leaves[8])
        out = render_dpges(sp, gs, sc.viewmat, sc.K, sc.width, sc.height, sc.background,
                           RenderOptions(backend=backend, return_maps=True))
        target = torch.linspace(0, 1, out.color.numel(), dtype=F64).reshape(out.color.shape)
        loss = (out.color - target).abs().mean() + 0.01 * (out.peel.color - target).abs().mean() + \
            0.08 * ((1 - out.peel.trans[..., -1]) ** 2).mean() + 0.1 * out.peel.depth.mean() + \
            0.05 * out.peel.normal.sum(-1).mean()
        loss.backward()
        outs[backend] = (out.color.detach(), [t.grad for t in leaves])
    _close("color", outs["torch"][0], outs["cpp"][0], F64_RTOL)
    for i, (a, b) in enumerate(zip(outs["torch"][1], outs["cpp"][1])):
        _close(f"grad[{i}]", a, b, 1e-9)


def test_compiled_results_do_not_depend_on_the_thread_count(ext):
    W, H = 45, 38
    gp, gcol, peel = _splat_inputs(W, H, 12, 80, 3, 5, F32)
    wts = _splat_weights(H, W, F32, 5)
    old = torch.get_num_threads()
    try:
        res = []
        for nt in (1, 2):
            torch.set_num_threads(nt)
            out, g = _run_splat(_cpp_splat(), gp, gcol, peel, True, True, wts)
            res.append((out, g))
    finally:
        torch.set_num_threads(old)
    (o1, g1), (o2, g2) = res
    assert torch.equal(o1.color, o2.color) and torch.equal(o1.weight, o2.weight) and torch.equal(o1.score, o2.score)
    for k in g1:
        assert torch.equal(g1[k], g2[k]), k


@pytest.mark.parametrize("kind", ["empty", "all_invalid"])
def test_degenerate_scenes(ext, kind):
    W, H, K = 20, 18, 3
    sc = random_scene(W, H, 4, 6, seed=1, dtype=F64)
    sp, gp = _project(sc)
    n, m = (0, 0) if kind == "empty" else (4, 6)
    sel_s, sel_g = slice(0, n), slice(0, m)
    sval = torch.zeros(n, dtype=torch.bool)
    gval = torch.zeros(m, dtype=torch.bool)
    col = torch.rand(n, 3, dtype=F64)
    M = _leaf(sp.transmats[sel_s])
    peel = _cpp_peel()(M, col, torch.zeros(n, dtype=F64), sp.means2d[sel_s], sp.radii[sel_s], sval, W, H,
                       background=sc.background, num_layers=K)
    assert torch.equal(peel.color, sc.background.expand(H, W, 3))
    assert bool((peel.trans == 1).all()) and bool((peel.ids == -1).all()) and bool((peel.n_layers == 0).all())
    assert bool(torch.isinf(peel.d_cull).all()) and bool(torch.isinf(peel.depths_adj).all())
    tr = _leaf(peel.trans)
    m2 = _leaf(gp.means2d[sel_g])
    out = _cpp_splat()(m2, gp.conics[sel_g], gp.opacities[sel_g], torch.rand(m, 3, dtype=F64), gp.depths[sel_g],
                       gp.radii[sel_g], gval, tr, peel.depths_adj, peel.d_cull, return_score=True)
    assert bool((out.color == 0).all()) and bool((out.weight == 0).all()) and bool((out.score == 0).all())
    (out.color.sum() + out.weight.sum() + peel.color.sum()).backward()
    assert bool((tr.grad == 0).all()) and bool((m2.grad == 0).all()) and m2.grad.shape == (m, 2)
    assert M.grad.shape == (n, 3, 3) and bool((M.grad == 0).all())


def test_one_huge_primitive_covering_the_image(ext):
    """A surfel and a Gaussian much larger than the image (many tiles, boxes clipped)."""
    W, H = 35, 27
    sc = random_scene(W, H, 1, 1, seed=2, dtype=F64, s_sigma_px=(40.0, 50.0), g_sigma_px=(30.0, 40.0),
                      s_max_tilt_deg=30.0)
    sp, gp = _project(sc)
    assert bool(sp.valid.all()) and bool(gp.valid.all())
    assert float(sp.radii.min()) > max(W, H) and float(gp.radii.min()) > max(W, H)
    col = torch.tensor([[0.3, 0.6, 0.9]], dtype=F64)
    wts = _peel_weights(H, W, 3, F64, 0)
    ref, gref = _run_peel(surfel_peel_reference, sp, col, torch.zeros(1, dtype=F64), sc.background, W, H, 3, 30.0,
                          True, wts)
    cpp, gcpp = _run_peel(_cpp_peel(), sp, col, torch.zeros(1, dtype=F64), sc.background, W, H, 3, 30.0, True, wts)
    assert int(ref.n_layers.sum()) == W * H  # the disc covers every pixel
    _compare_peel(ref, cpp, gref, gcpp, F64_RTOL)
    peel = surfel_peel_reference(sp.transmats, col, torch.zeros(1, dtype=F64), sp.means2d, sp.radii, sp.valid, W, H,
                                 background=sc.background, num_layers=3, w=0.9)  # semi-transparent: T_1 in (0,1)
    gcol = torch.tensor([[0.8, -0.1, 0.4]], dtype=F64)
    swts = _splat_weights(H, W, F64, 0)
    sref, sgref = _run_splat(gaussian_splat_reference, gp, gcol, peel, True, True, swts)
    scpp, sgcpp = _run_splat(_cpp_splat(), gp, gcol, peel, True, True, swts)
    assert float(sref.weight.detach().min()) > 0
    _compare_splat(sref, scpp, sgref, sgcpp, F64_RTOL, True, True)


def test_score_is_the_max_normalised_contribution(ext):
    """score_i = max_px max_ch|c_i| alpha_i t_s / (1 + W_G), checked by brute force in Python."""
    W, H = 18, 15
    gp, gcol, peel = _splat_inputs(W, H, 5, 12, 3, 8, F64)
    out = _cpp_splat()(gp.means2d, gp.conics, gp.opacities, gcol, gp.depths, gp.radii, gp.valid, peel.trans,
                       peel.depths_adj, peel.d_cull, return_score=True)
    best = torch.zeros(12, dtype=F64)
    for i in range(12):
        if not bool(gp.valid[i]):
            continue
        for py in range(H):
            for px in range(W):
                dx, dy = px + 0.5 - float(gp.means2d[i, 0]), py + 0.5 - float(gp.means2d[i, 1])
                if max(abs(dx), abs(dy)) > float(gp.radii[i]):
                    continue
                a, b, c = (float(v) for v in gp.conics[i])
                al = float(gp.opacities[i]) * math.exp(-0.5 * (a * dx * dx + 2 * b * dx * dy + c * dy * dy))
                d = float(gp.depths[i])
                if al < MIN_G or not d < float(peel.d_cull[py, px]):
                    continue
                m = int((peel.depths_adj[py, px, :2] <= d).sum())
                t = float(peel.trans[py, px, m])
                v = float(gcol[i].abs().max()) * al * t / (1 + float(out.weight[py, px]))
                best[i] = max(float(best[i]), v)
    assert float(best.max()) > 0
    _close("score", best, out.score, 1e-12)


def test_exp_fast_accuracy(ext):
    """The kernels' inline exp (vector_math.h) against exact exp: relative error below one float32
    epsilon (measured 0.62 eps; torch's float32 exp: 0.52 eps) and below 4e-16 in float64
    (measured 2.2e-16), over its whole range; clamped (finite) beyond."""
    x64 = torch.linspace(-87.0, 88.0, 400001, dtype=F64)
    ref = torch.exp(x64)
    y32 = ext.exp_fast(x64.to(F32)).to(F64)
    ref32 = torch.exp(x64.to(F32).to(F64))  # exact exp of the float32 inputs
    assert float(((y32 - ref32).abs() / ref32).max()) <= torch.finfo(F32).eps
    y64 = ext.exp_fast(x64)
    assert float(((y64 - ref) / ref).abs().max()) <= 4e-16
    big = ext.exp_fast(torch.tensor([-1e4, 1e4, 0.0], dtype=F32))
    assert bool(torch.isfinite(big).all()) and float(big[2]) == 1.0


def test_calling_conventions_and_inconsistent_backward_inputs(ext):
    """surfel_peel_cpp(ext, ...) == surfel_peel_cpp(...); a backward fed layers that do not come
    from its forward's binning fails with a clear error instead of writing out of bounds."""
    W, H = 22, 19
    sc = random_scene(W, H, 6, 0, seed=4, dtype=F64, s_sigma_px=(1.5, 4.0))
    sp, _ = _project(sc)
    col = torch.rand(6, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    eps = torch.zeros(6, dtype=F64)
    a = _cpp_peel()(ext, sp.transmats, col, eps, sp.means2d, sp.radii, sp.valid, W, H, background=sc.background)
    b = _cpp_peel()(sp.transmats, col, eps, sp.means2d, sp.radii, sp.valid, W, H, background=sc.background)
    assert torch.equal(a.color, b.color) and torch.equal(a.ids, b.ids)
    outs = ext.peel_forward(sp.transmats, col, eps, sp.means2d, sp.radii, sp.valid, torch.empty(0, dtype=F64),
                            sc.background, W, H, 3, 30.0, 0.2, False)
    ids, nl, le, tp, te, ep, pp = outs[3], outs[7], outs[10], outs[11], outs[12], outs[13], outs[14]
    assert int(nl.max()) > 0
    e = torch.empty(0, dtype=F64)
    g = torch.ones(H, W, 3, dtype=F64)
    ext.peel_backward(sp.transmats, col, e, sc.background, ids, le, nl, tp, te, ep, pp, W, H, 3, 30.0, 0.2, g, e, e,
                      e, e)
    bad_ids = torch.where(ids >= 0, (ids + 1) % 6, ids)
    with pytest.raises(RuntimeError, match="do not match the binning"):
        ext.peel_backward(sp.transmats, col, e, sc.background, bad_ids, le, nl, tp, te, ep, pp, W, H, 3, 30.0, 0.2,
                          g, e, e, e, e)


def test_gradcheck_compiled_peel_and_splat(ext, one_thread):
    """Finite differences through the compiled kernels themselves (independent of the reference),
    on an 8x8 float64 scene asserted to lie away from every discontinuity of the model."""
    from torch.autograd import gradcheck

    from kernel_scenes import splat_margins, surfel_margins

    sc = random_scene(8, 8, n_surfels=4, n_gaussians=6, seed=1, s_sigma_px=(0.6, 1.2))
    sp, gp = _project(sc)
    m = surfel_margins(sp, 8, 8, w=30.0)
    assert min(m.values()) > 1e-3, m
    col = torch.rand(4, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    peel_fn, splat_fn = _cpp_peel(), _cpp_splat()
    out = peel_fn(sp.transmats, col, sc.surfels.eps, sp.means2d, sp.radii, sp.valid, 8, 8, background=sc.background)
    A = out.alphas
    assert int(((A > 0) & (A < 1)).sum()) > 10 and int((A == 1).sum()) > 10  # rims and opaque cores

    def f_peel(tm, c, nrm):
        o = peel_fn(tm, c, sc.surfels.eps, sp.means2d, sp.radii, sp.valid, 8, 8, background=sc.background,
                    normals=nrm, return_maps=True)
        return o.color, o.trans, o.alphas, o.depth, o.normal

    assert gradcheck(f_peel, (_leaf(sp.transmats), _leaf(col), _leaf(sp.normals)))
    assert splat_margins(gp, out, 8, 8)["alpha"] > 1e-3
    gcol = torch.rand(6, 3, dtype=F64, generator=torch.Generator().manual_seed(2))

    def f_splat(m2, cn, op, c, tr):
        o = splat_fn(m2, cn, op, c, gp.depths, gp.radii, gp.valid, tr, out.depths_adj, out.d_cull)
        return o.color, o.weight

    args = tuple(_leaf(t) for t in (gp.means2d, gp.conics, gp.opacities, gcol, out.trans))
    assert gradcheck(f_splat, args)


def test_kernel_threads_split(ext):
    """Inside kernel_threads(n) torch's own ops see one thread and a kernel call sees n; both are
    restored after, also when the block raises."""
    from dpges.kernels._build import kernel_threads

    before = torch.get_num_threads()
    n = before + 2
    assert ext.num_threads() == before
    with pytest.raises(KeyError):
        with kernel_threads(n):
            assert torch.get_num_threads() == 1
            assert ext.num_threads() == n
            assert torch.get_num_threads() == 1  # restored after the call
            raise KeyError
    assert torch.get_num_threads() == before and ext.num_threads() == before
