"""Compiled SH / spherical-beta colour (csrc/colour.cpp) against the PyTorch reference.

Outputs and every gradient (sh, sb, view direction -> means) for degrees 0..3, with and without
the clamp, in float64 (~1e-12) and float32 (1e-5 relative); a gradcheck of the compiled op in
float64 away from the kinks; large-exponent and linear-softplus branches; thread independence;
colour_at (directions and split SH inside the kernel) against the torch composition, with
finite differences of both.
"""

from __future__ import annotations

import pytest
import torch
from torch.autograd import gradcheck

from dpges.kernels._build import load_extension
from dpges.kernels._colour_cpp import EXT
from dpges.kernels.colour import colour_at, eval_sh, sb_colour, sh_colour, view_dirs

F64 = torch.float64


@pytest.fixture(scope="module", autouse=True)
def ext():
    return load_extension(*EXT)


def _inputs(n, coeffs, dtype, seed, lobes=2):
    g = torch.Generator().manual_seed(seed)
    sh = 0.5 * torch.randn(n, coeffs, 3, generator=g)
    sh[:, 0] *= 4.0  # so that the DC alone drives some colours below 0 (the clamp)
    sh = sh.to(dtype).requires_grad_(True)
    sb = torch.randn(n, lobes, 6, generator=g)
    sb[..., 5] *= 0.5
    sb[..., :3] *= 2.0
    sb = sb.to(dtype).requires_grad_(True)
    means = torch.randn(n, 3, generator=g).to(dtype).requires_grad_(True)
    campos = torch.tensor([0.3, -0.2, -4.0], dtype=dtype)
    return sh, sb, means, campos


def _run(fn, inputs, seed):
    out = fn()
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed + 1)).to(out.dtype)
    grads = torch.autograd.grad(out, inputs, g, allow_unused=True)
    return [out] + [torch.zeros_like(x) if q is None else q for q, x in zip(grads, inputs)]


def _rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


@pytest.mark.parametrize("dtype,tol", [(F64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("model", ["sh", "sh_clamped", "sb"])
def test_compiled_colour_matches_reference(dtype, tol, degree, model):
    sh, sb, means, campos = _inputs(300, 16, dtype, seed=10 * degree + len(model))
    res = {}
    for be in ("torch", "cpp"):
        if model == "sb":
            fn = lambda: sb_colour(sh, sb, view_dirs(means, campos), degree, backend=be)  # noqa: E731
            res[be] = _run(fn, [sh, sb, means], seed=degree)
        else:
            fn = lambda: sh_colour(sh, view_dirs(means, campos), degree, clamp=model == "sh_clamped",  # noqa: E731
                                   backend=be)
            res[be] = _run(fn, [sh, means], seed=degree)
    names = ["colour", "d_sh", "d_sb", "d_means"] if model == "sb" else ["colour", "d_sh", "d_means"]
    for name, a, b in zip(names, res["cpp"], res["torch"]):
        if b.abs().max() == 0:
            assert a.abs().max() == 0, name
            continue
        assert _rel(a, b) < tol, (name, _rel(a, b))
    # the clamp really is exercised (for SB the base colour's: lobes only add): some values below 0
    if model != "sh":
        base = 0.5 + eval_sh(sh, view_dirs(means, campos), degree)
        assert (base < 0).any() and (base > 0).any()
    # coefficients above the active degree get exactly zero gradient
    nb = (degree + 1) ** 2
    assert (res["cpp"][1][:, nb:] == 0).all()


def test_gradcheck_compiled_colour():
    sh, sb, means, campos = _inputs(6, 4, F64, seed=3)
    with torch.no_grad():  # keep every output and every lobe away from its kink
        sh[:, 0] += 2.0
        sb[..., 3] = 0.3 * sb[..., 3]
        sb[..., 4] = 0.3 * sb[..., 4]
        means.copy_(torch.tensor([0.3, -0.2, 0.0], dtype=F64) + 0.2 * means)
        dirs = view_dirs(means, campos)
        st = torch.sin(sb[..., 3])
        mu = torch.stack([st * torch.cos(sb[..., 4]), st * torch.sin(sb[..., 4]), torch.cos(sb[..., 3])], -1)
        assert ((mu * dirs[:, None]).sum(-1) > 1e-3).all()
        assert (0.5 + eval_sh(sh, dirs, 1) > 1e-3).all()
    assert gradcheck(lambda a, b, m: sb_colour(a, b, view_dirs(m, campos), 1, backend="cpp"), (sh, sb, means))
    assert gradcheck(lambda a, m: sh_colour(a, view_dirs(m, campos), 1, backend="cpp"), (sh, means))


def test_extreme_lobe_parameters():
    """Sharp lobes (e = 4 e^3 ~ 80), lobes facing away, and raw colours in softplus's linear branch."""
    sh, sb, means, campos = _inputs(200, 1, F64, seed=5)
    with torch.no_grad():
        sb[:50, :, 5] = 3.0
        sb[50:100, :, :3] = 5.0  # beta x = 34.7 > 20: linear branch
        sb[100:150, :, 3] = torch.pi  # pointing away from +z
    res = {be: _run(lambda: sb_colour(sh, sb, view_dirs(means, campos), 0, backend=be), [sh, sb, means], 0)
           for be in ("torch", "cpp")}
    for a, b in zip(res["cpp"], res["torch"]):
        assert torch.isfinite(a).all()
        assert _rel(a, b) < 1e-12


def test_compiled_colour_is_thread_independent():
    sh, sb, means, campos = _inputs(5000, 16, torch.float32, seed=9)
    old = torch.get_num_threads()
    outs = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            outs.append(_run(lambda: sb_colour(sh, sb, view_dirs(means, campos), 3, backend="cpp"),
                             [sh, sb, means], 0))
    finally:
        torch.set_num_threads(old)
    for a, b in zip(*outs):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_a_primitives_colour_does_not_depend_on_its_batch(dtype):
    """The lobes run in fixed SIMD blocks with no scalar tail (csrc/colour.cpp::sb_lobes): a
    primitive gets the same bits whether it sits at the start, the middle or the end of the batch
    (vector libm rounds differently from scalar libm, so a tail loop would break this)."""
    sh, sb, means, campos = _inputs(203, 9, dtype, seed=4, lobes=3)
    full = _run(lambda: sb_colour(sh, sb, view_dirs(means, campos), 2, backend="cpp"), [sh, sb, means], 0)
    for lo, hi in ((0, 1), (5, 22), (101, 203), (190, 203)):
        sl = [x.detach()[lo:hi].clone().requires_grad_(True) for x in (sh, sb, means)]
        out = sb_colour(sl[0], sl[1], view_dirs(sl[2], campos), 2, backend="cpp")
        g = torch.randn(full[0].shape, generator=torch.Generator().manual_seed(1)).to(dtype)[lo:hi]
        grads = torch.autograd.grad(out, sl, g)
        assert torch.equal(out, full[0][lo:hi]), (lo, hi)
        for a, b in zip(grads, full[1:]):
            assert torch.equal(a, b[lo:hi]), (lo, hi)


# ---- colour_at: view directions and split SH inside the kernel -----------------------------------

@pytest.mark.parametrize("dtype,tol", [(F64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("layout,degree,model", [("split", 3, "sh"), ("split", 1, "sh"), ("whole", 2, "sh"),
                                                  ("dc", 0, "sh"), ("dc", 0, "sb"), ("split", 2, "sb")])
def test_colour_at_matches_reference(dtype, tol, layout, degree, model):
    """colour_at's kernel against the torch composition cat + view_dirs + sh/sb_colour: outputs
    and the gradients of means (through the direction), sh_dc, sh_rest and sb."""
    sh, sb, means, campos = _inputs(300, 16, dtype, seed=11 + degree)
    sh = sh.detach()
    if layout == "split":
        dc, rest = sh[:, :1].clone().requires_grad_(True), sh[:, 1:].clone().requires_grad_(True)
    elif layout == "whole":
        dc, rest = sh.clone().requires_grad_(True), None
    else:
        dc, rest = sh[:, :1].clone().requires_grad_(True), None
    lobes = sb if model == "sb" else None
    inputs = [t for t in (means, dc, rest, lobes) if t is not None]
    res = {be: _run(lambda: colour_at(means, campos, dc, rest, degree, sb=lobes, backend=be), inputs, seed=degree)
           for be in ("torch", "cpp")}
    for i, (a, b) in enumerate(zip(res["cpp"], res["torch"])):
        assert a.shape == b.shape and a.dtype == dtype, i
        assert _rel(a, b) < tol, (i, _rel(a, b))
    if degree < 3 and layout != "dc":  # coefficients above the active degree get exact zeros
        d_sh = torch.cat([res["cpp"][2], res["cpp"][3]], 1) if rest is not None else res["cpp"][2]
        used = (degree + 1) ** 2
        assert d_sh.shape[1] == 16 and (d_sh[:, used:] == 0).all() and (d_sh[:, :used] != 0).any()


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_colour_at_gradcheck(backend):
    """Finite differences in float64 of the kernel and of the reference itself (split SH, degree
    3, and SB on a DC-only leaf), away from the clamp and lobe kinks."""
    sh, sb, means, campos = _inputs(12, 16, F64, seed=21)
    with torch.no_grad():
        sh[:, 0] = sh[:, 0].abs() + 3.0  # every SH colour well above the clamp
        sb[..., 5] = 0.0
    dc, rest = sh[:, :1].detach().clone().requires_grad_(True), sh[:, 1:].detach().clone().requires_grad_(True)
    assert gradcheck(lambda m, a, b: colour_at(m, campos, a, b, 3, backend=backend), (means, dc, rest))
    with torch.no_grad():  # lobes that face every view direction (no max(0, .) kink)
        dirs = view_dirs(means, campos)
        th = torch.acos(dirs[:, 2].clamp(-1, 1))
        ph = torch.atan2(dirs[:, 1], dirs[:, 0])
        sb[..., 3] = th[:, None] + 0.05 * sb[..., 3]
        sb[..., 4] = ph[:, None] + 0.05 * sb[..., 4]
    assert gradcheck(lambda m, a, b: colour_at(m, campos, a, None, 0, sb=b, backend=backend), (means, dc, sb))


def test_colour_at_refusals():
    sh, _, means, campos = _inputs(10, 16, torch.float32, seed=3)
    with pytest.raises(Exception, match="sh_dc"):  # with sh_rest the DC leaf holds one coefficient
        colour_at(means, campos, sh, sh[:, 1:], 3, backend="cpp")
    with pytest.raises(Exception, match="degree 3 needs 16"):
        colour_at(means, campos, sh[:, :1], sh[:, 1:9], 3, backend="cpp")
    with pytest.raises(Exception, match="SH degree"):
        colour_at(means, campos, sh, None, 4, backend="cpp")


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_colour_at_lobe_stash_is_exact(ext, dtype):
    """The backward that reuses the forward's spherical-beta lobe terms gives bitwise the
    gradients of the one that evaluates them again, and the stash is only made when asked."""
    sh, sb, means, campos = _inputs(333, 1, dtype, seed=8, lobes=3)
    args = (means.detach(), campos, sh.detach(), means.new_empty(0), sb.detach())
    g = torch.randn(333, 3, generator=torch.Generator().manual_seed(2)).to(dtype)
    out, terms = ext.colour_at_forward(*args, 0, True, True)
    out2, none = ext.colour_at_forward(*args, 0, True, False)
    assert torch.equal(out, out2) and none.numel() == 0 and terms.numel() == 14 * 333 * 3
    with_terms = ext.colour_at_backward(*args, 0, True, g, terms)
    recomputed = ext.colour_at_backward(*args, 0, True, g, means.new_empty(0))
    for a, b in zip(with_terms, recomputed):
        assert torch.equal(a, b)
    with pytest.raises(RuntimeError, match="stash"):
        ext.colour_at_backward(*args, 0, True, g, terms[:-1])


def test_colour_at_thread_independent(ext):
    sh, sb, means, campos = _inputs(5000, 16, torch.float32, seed=4)
    dc, rest = sh[:, :1].detach().clone().requires_grad_(True), sh[:, 1:].detach().clone().requires_grad_(True)
    outs = []
    for nt in (1, 2):
        ext.set_threads(nt)
        outs.append(_run(lambda: colour_at(means, campos, dc, rest, 3, backend="cpp"), [means, dc, rest], 0)
                    + _run(lambda: colour_at(means, campos, dc, None, 0, sb=sb, backend="cpp"), [means, dc, sb], 1))
    ext.set_threads(0)
    for a, b in zip(*outs):
        assert torch.equal(a, b)


@pytest.mark.parametrize("layout", ["split", "whole", "sb"])
def test_colour_at_no_primitives(layout):
    """An empty set: (0, 3) colours and gradients shaped like their inputs, as the reference."""
    means = torch.zeros(0, 3, requires_grad=True)
    campos = torch.zeros(3)
    dc = torch.zeros(0, 16 if layout == "whole" else 1, 3, requires_grad=True)
    rest = torch.zeros(0, 15, 3, requires_grad=True) if layout == "split" else None
    sb = torch.zeros(0, 2, 6, requires_grad=True) if layout == "sb" else None
    deg = 0 if layout == "sb" else 3
    out = colour_at(means, campos, dc, rest, deg, sb=sb, backend="cpp")
    assert out.shape == (0, 3)
    inputs = [t for t in (means, dc, rest, sb) if t is not None]
    for g, x in zip(torch.autograd.grad(out.sum(), inputs, allow_unused=True), inputs):
        assert g is not None and g.shape == x.shape


def test_colour_at_camera_gradient_goes_to_the_reference():
    """The kernel has no gradient in campos: a campos that requires one is served by the
    reference (as project_surfels does for the camera), so nothing is silently dropped."""
    sh, _, means, campos = _inputs(50, 16, F64, seed=6)
    campos = campos.clone().requires_grad_(True)
    for be in ("cpp", "auto"):
        out = colour_at(means, campos, sh, None, 3, backend=be)
        g, = torch.autograd.grad(out.sum(), campos)
        ref, = torch.autograd.grad(colour_at(means, campos, sh, None, 3, backend="torch").sum(), campos)
        assert torch.equal(g, ref) and g.abs().max() > 0


def test_colour_at_stashes_lobe_terms_only_for_a_backward(monkeypatch):
    """The wrapper asks the forward for the lobe terms only when a backward will follow."""
    from dpges.kernels import _colour_cpp

    seen = []
    orig = _colour_cpp._ColourAtFn.apply
    monkeypatch.setattr(_colour_cpp._ColourAtFn, "apply", lambda *a: seen.append(a[-1]) or orig(*a))
    sh, sb, means, campos = _inputs(20, 1, torch.float32, seed=7)
    colour_at(means, campos, sh, None, 0, sb=sb, backend="cpp")
    with torch.no_grad():
        colour_at(means, campos, sh, None, 0, sb=sb, backend="cpp")
    colour_at(means.detach(), campos, sh.detach(), None, 0, sb=sb.detach(), backend="cpp")
    colour_at(means, campos, sh, None, 0, backend="cpp")  # SH colour: no lobes to keep
    assert seen == [True, False, False, False]
