"""Compiled L1 + SSIM (csrc/image_loss.cpp) against the PyTorch reference.

Both values and the gradient in the render, in float64 (~1e-12) and float32 (1e-5 relative), on
square, non-square and smaller-than-the-window images (the zero padding at every border); a
gradcheck of the compiled op in float64 (the reference's own gradcheck is in test_metrics.py);
bit-identical results at 1 and 2 threads; the layouts and arguments it refuses.  The same for
stage A's normal consistency against the depth-derived normal (and a plane, where it is known).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

from dpges.kernels._build import load_extension
from dpges.kernels._image_loss_cpp import EXT
from dpges.kernels.geometry import normal_consistency_from_depth
from dpges.kernels.ssim import l1_ssim, ssim
from dpges.train.losses import rgb_loss

F64 = torch.float64


@pytest.fixture(scope="module", autouse=True)
def ext():
    return load_extension(*EXT)


def _pair(h, w, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(h, w, 3, generator=g)
    # a render near the ground truth (as in training) with some pixels equal to it (L1's kink)
    img = (gt + 0.1 * torch.randn(h, w, 3, generator=g)).clamp(0, 1)
    img[: h // 3, : w // 4] = gt[: h // 3, : w // 4]
    return img.to(dtype).requires_grad_(True), gt.to(dtype)


def _rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


@pytest.mark.parametrize("dtype,tol", [(F64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("h,w", [(32, 32), (23, 41), (7, 5), (1, 13)])
def test_compiled_l1_ssim_matches_reference(dtype, tol, h, w):
    img, gt = _pair(h, w, dtype, seed=h * 100 + w)
    res = {}
    for be in ("torch", "cpp"):
        l1, s = l1_ssim(img, gt, backend=be)
        # a weighted sum, so a swapped or mis-scaled gradient of either term shows
        d_img, = torch.autograd.grad(0.7 * l1 - 1.3 * s, img)
        res[be] = (l1, s, d_img)
    for name, a, b in zip(("l1", "ssim", "d_img"), res["cpp"], res["torch"]):
        assert a.dtype == dtype and a.shape == b.shape, name
        assert _rel(a, b) < tol, (name, _rel(a, b))


def test_compiled_l1_ssim_gradcheck():
    img, gt = _pair(9, 12, F64, seed=3)
    img = img.detach()
    img[: 3, : 3] += 0.05  # gradcheck steps across L1's kink where img == gt
    img.requires_grad_(True)
    assert gradcheck(lambda x: l1_ssim(x, gt, backend="cpp")[1], (img,), eps=1e-6, atol=1e-8)
    assert gradcheck(lambda x: l1_ssim(x, gt, backend="cpp")[0], (img,), eps=1e-6, atol=1e-8)


def test_identical_images_give_ssim_one_and_no_l1():
    x = torch.rand(20, 17, 3)
    l1, s = (t.detach() for t in l1_ssim(x.clone().requires_grad_(True), x, backend="cpp"))
    assert float(l1) == 0.0
    assert float(s) == pytest.approx(1.0, abs=1e-6)
    assert float(s) == pytest.approx(float(ssim(x, x)), abs=1e-6)


def test_same_bits_at_one_and_two_threads(ext):
    img, gt = _pair(64, 48, torch.float32, seed=5)
    out = {}
    try:
        for n in (1, 2):
            ext.set_threads(n)
            l1, s = l1_ssim(img, gt, backend="cpp")
            d, = torch.autograd.grad(l1 + s, img)
            out[n] = (l1, s, d)
    finally:
        ext.set_threads(0)
    for a, b in zip(out[1], out[2]):
        assert torch.equal(a, b)


def test_rgb_loss_backends_agree():
    img, gt = _pair(30, 26, torch.float32, seed=8)
    a = rgb_loss(img, gt, 0.2, backend="cpp")
    b = rgb_loss(img, gt, 0.2, backend="torch")
    assert a.item() == pytest.approx(b.item(), rel=1e-6)
    ga, = torch.autograd.grad(a, img)
    gb, = torch.autograd.grad(b, img)
    assert _rel(ga, gb) < 1e-5


def test_refusals():
    x = torch.rand(8, 8, 3)
    with pytest.raises(ValueError, match="shapes differ"):
        l1_ssim(x, torch.rand(8, 9, 3))
    with pytest.raises(ValueError, match="compiled op"):
        l1_ssim(x, x.clone().requires_grad_(True), backend="cpp")
    with pytest.raises(ValueError, match="compiled op"):
        l1_ssim(x.permute(2, 0, 1), x.permute(2, 0, 1), backend="cpp")
    # the reference takes what the compiled op does not, with the same values
    y = torch.rand(8, 8, 3, requires_grad=True)
    l1, s = l1_ssim(x, y)
    assert float(s) == pytest.approx(float(ssim(x, y)), abs=1e-7)


# ---- normal consistency against the depth-derived normal (stage A's L_n) -------------------------

def _normal_inputs(h, w, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    depth = 3.0 + 0.4 * xs - 0.3 * ys + 0.2 * torch.sin(3 * xs * ys) + 0.01 * torch.randn(h, w, generator=g)
    normal = torch.randn(h, w, 3, generator=g)
    weight = torch.rand(h, w, generator=g)
    ang = 0.4
    V = torch.eye(4)
    V[:3, :3] = torch.tensor([[math.cos(ang), 0.0, math.sin(ang)], [0.0, 1.0, 0.0], [-math.sin(ang), 0.0, math.cos(ang)]])
    V[:3, 3] = torch.tensor([0.2, -0.1, 0.5])
    K = torch.tensor([[1.1 * w, 0.0, 0.45 * w], [0.0, 1.2 * w, 0.55 * h], [0.0, 0.0, 1.0]])
    return (depth.to(dtype).requires_grad_(True), normal.to(dtype).requires_grad_(True), weight.to(dtype),
            V.to(dtype), K.to(dtype))


@pytest.mark.parametrize("dtype,tol", [(F64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("h,w", [(32, 32), (23, 41), (3, 3), (2, 7)])
def test_compiled_normal_consistency_matches_reference(dtype, tol, h, w):
    """The loss and its gradients in the normal and the depth, against depth_to_normal + the
    weighted mean of the reference (2x7: no interior pixel, the loss is 1 everywhere)."""
    depth, normal, weight, V, K = _normal_inputs(h, w, dtype, seed=h + w)
    res = {}
    for be in ("torch", "cpp"):
        loss = normal_consistency_from_depth(normal, depth, weight, V, K, backend=be)
        grads = torch.autograd.grad(1.7 * loss, (normal, depth), allow_unused=True)  # no interior: no depth term
        res[be] = (loss, *(torch.zeros_like(x) if q is None else q for q, x in zip(grads, (normal, depth))))
    for name, a, b in zip(("loss", "d_normal", "d_depth"), res["cpp"], res["torch"]):
        assert a.dtype == dtype and a.shape == b.shape, name
        assert _rel(a, b) < tol or (a - b).abs().max() < 1e-30, (name, _rel(a, b))
    if min(h, w) < 3:
        assert float(res["cpp"][0]) == 1.0 and (res["cpp"][2] == 0).all()


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_normal_consistency_gradcheck(backend):
    """Finite differences in float64 of the kernel and of the reference itself."""
    depth, normal, weight, V, K = _normal_inputs(7, 9, F64, seed=5)
    assert gradcheck(lambda n, d: normal_consistency_from_depth(n, d, weight, V, K, backend=backend), (normal, depth))


def test_normal_consistency_of_a_plane():
    """A tilted plane rendered with its own normal and weight 1: every interior pixel's depth
    normal equals the rendered one, so the loss is the border's share (1 per border pixel) and it
    faces the camera (n . view ray < 0)."""
    h, w = 20, 30
    V, K = torch.eye(4, dtype=F64), torch.tensor([[30.0, 0.0, 15.0], [0.0, 30.0, 10.0], [0.0, 0.0, 1.0]], dtype=F64)
    n_plane = torch.tensor([0.3, -0.2, -1.0], dtype=F64)
    n_plane = n_plane / n_plane.norm()
    xs, ys = (torch.arange(w, dtype=F64) + 0.5 - 15.0) / 30.0, (torch.arange(h, dtype=F64) + 0.5 - 10.0) / 30.0
    rays = torch.stack([xs[None, :].expand(h, w), ys[:, None].expand(h, w), torch.ones(h, w, dtype=F64)], -1)
    depth = -4.0 / (rays @ n_plane)  # the plane n . P = 4 (the camera sits on the side n points to)
    normal = n_plane.expand(h, w, 3).clone()
    loss = normal_consistency_from_depth(normal, depth, torch.ones(h, w, dtype=F64), V, K, backend="cpp")
    border = h * w - (h - 2) * (w - 2)
    assert float(loss) == pytest.approx(border / (h * w), abs=1e-12)
    flipped = normal_consistency_from_depth(-normal, depth, torch.ones(h, w, dtype=F64), V, K, backend="cpp")
    assert float(flipped) == pytest.approx((border + 2 * (h - 2) * (w - 2)) / (h * w), abs=1e-12)


def test_normal_consistency_thread_independent(ext):
    depth, normal, weight, V, K = _normal_inputs(64, 48, torch.float32, seed=9)
    outs = []
    for nt in (1, 2):
        ext.set_threads(nt)
        loss = normal_consistency_from_depth(normal, depth, weight, V, K, backend="cpp")
        outs.append((loss, *torch.autograd.grad(loss, (normal, depth))))
    ext.set_threads(0)
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_normal_consistency_camera_gradient_and_no_grad(monkeypatch):
    """A camera that requires grad is served by the reference (the kernel has no camera
    gradient); under no_grad the kernel is not asked for the gradients."""
    from dpges.kernels import _image_loss_cpp

    depth, normal, weight, V, K = _normal_inputs(9, 11, F64, seed=2)
    Vg = V.clone().requires_grad_(True)
    loss = normal_consistency_from_depth(normal, depth, weight, Vg, K, backend="cpp")
    g, = torch.autograd.grad(loss, Vg)
    ref, = torch.autograd.grad(normal_consistency_from_depth(normal, depth, weight, Vg, K, backend="torch"), Vg)
    assert torch.equal(g, ref) and g.abs().max() > 0
    seen = []
    orig = _image_loss_cpp._NormalConsistencyFn.apply
    monkeypatch.setattr(_image_loss_cpp._NormalConsistencyFn, "apply", lambda *a: seen.append(a[-1]) or orig(*a))
    normal_consistency_from_depth(normal, depth, weight, V, K, backend="cpp")
    with torch.no_grad():
        normal_consistency_from_depth(normal, depth, weight, V, K, backend="cpp")
    assert seen == [True, False]
