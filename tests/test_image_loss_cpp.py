"""Compiled L1 + SSIM (csrc/image_loss.cpp) against the PyTorch reference.

Both values and the gradient in the render, in float64 (~1e-12) and float32 (1e-5 relative), on
square, non-square and smaller-than-the-window images (the zero padding at every border); a
gradcheck of the compiled op in float64 (the reference's own gradcheck is in test_metrics.py);
bit-identical results at 1 and 2 threads; the layouts and arguments it refuses.
"""

from __future__ import annotations

import pytest
import torch
from torch.autograd import gradcheck

from dpges.kernels._build import load_extension
from dpges.kernels._image_loss_cpp import EXT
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
