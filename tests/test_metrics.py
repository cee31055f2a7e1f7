"""PSNR, SSIM, FLIP and the LPIPS-unavailable path (no weights needed here)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dpges.eval.lpips_weights import WeightsUnavailable
from dpges.eval.metrics import LPIPSMetric, MetricInputError, compute_metrics, flip, psnr, ssim
from dpges.kernels.ssim import gaussian_window, ssim_map
from dpges.kernels.ssim import ssim as ssim_t


def _textured(h=48, w=56, seed=0, dtype=torch.float32) -> torch.Tensor:
    """(H, W, 3) image in [0.1, 0.9] with smooth shading, edges and texture."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    base = torch.stack([x, y, 0.5 * (x + y)], -1)
    tex = 0.5 + 0.5 * torch.sin(25 * x + 7 * y)[..., None] * torch.tensor([1.0, 0.5, -0.7])
    img = 0.4 * base + 0.3 * tex + 0.2 * torch.rand(h, w, 3, generator=g)
    img[h // 4 : h // 2, w // 3 : 2 * w // 3] = torch.tensor([0.9, 0.2, 0.1])
    return (0.1 + 0.8 * (img - img.min()) / (img.max() - img.min())).to(dtype)


# ---------------------------------------------------------------- PSNR


def test_psnr_identical_is_inf():
    a = _textured()
    assert psnr(a, a.clone()) == math.inf


def test_psnr_uniform_offset_exact():
    a = _textured()  # in [0.1, 0.9], so +0.05 stays in range
    # MSE = 0.05^2 exactly (up to float32 rounding of the pixel values) -> 26.0206 dB
    expected = 10 * math.log10(1 / 0.05**2)
    got = psnr(a + 0.05, a)
    assert abs(got - expected) < 1e-4, (got, expected)


def test_psnr_gaussian_noise_known_sigma():
    g = torch.Generator().manual_seed(1)
    gt = torch.full((256, 256, 3), 0.5)
    sigma = 0.03  # 0.5 / 0.03 = 16.7 sigma: no clipping happens
    noisy = gt + sigma * torch.randn(gt.shape, generator=g)
    assert float(noisy.min()) > 0 and float(noisy.max()) < 1
    expected = 10 * math.log10(1 / sigma**2)
    # 196608 samples: the sample MSE has relative std sqrt(2/N) = 0.32%, i.e. 0.014 dB.
    assert abs(psnr(noisy, gt) - expected) < 0.05


def test_psnr_layouts_and_numpy_agree():
    a, b = _textured(seed=0), _textured(seed=1)
    v = psnr(a, b)
    assert psnr(a.permute(2, 0, 1), b.permute(2, 0, 1)) == pytest.approx(v, abs=1e-12)
    assert psnr(a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]) == pytest.approx(v, abs=1e-12)
    assert psnr(a.numpy(), b.numpy()) == pytest.approx(v, abs=1e-12)
    mse = float(((a.double() - b.double()) ** 2).mean())
    assert v == pytest.approx(-10 * math.log10(mse), abs=1e-9)


# ---------------------------------------------------------------- SSIM


def test_ssim_identical_is_one():
    a = _textured()
    assert ssim(a, a.clone()) == pytest.approx(1.0, abs=1e-6)


def test_window_is_normalised_gaussian():
    w = gaussian_window(11, 1.5, channels=1, dtype=torch.float64)[0, 0]
    assert w.shape == (11, 11)
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-12)
    # ratio between centre and a pixel at distance 1 along an axis: exp(1 / (2 * 1.5^2))
    assert float(w[5, 5] / w[5, 6]) == pytest.approx(math.exp(1 / 4.5), rel=1e-12)


def test_ssim_matches_bruteforce_with_zero_padding():
    """Independent loop-per-window SSIM (numpy, float64) including the zero-padded border."""
    a = _textured(9, 10, seed=3, dtype=torch.float64)
    b = _textured(9, 10, seed=4, dtype=torch.float64)
    ws, s = 11, 1.5
    r = np.arange(ws) - ws // 2
    g = np.exp(-(r**2) / (2 * s * s))
    g /= g.sum()
    win = np.outer(g, g)
    pad = ws // 2
    A = np.pad(a.numpy(), ((pad, pad), (pad, pad), (0, 0)))
    B = np.pad(b.numpy(), ((pad, pad), (pad, pad), (0, 0)))
    c1, c2 = 0.01**2, 0.03**2
    vals = np.zeros(a.shape)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            for c in range(3):
                pa, pb = A[i : i + ws, j : j + ws, c], B[i : i + ws, j : j + ws, c]
                ma, mb = (win * pa).sum(), (win * pb).sum()
                va = (win * pa * pa).sum() - ma * ma
                vb = (win * pb * pb).sum() - mb * mb
                cov = (win * pa * pb).sum() - ma * mb
                vals[i, j, c] = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))
    got = ssim_map(a, b)[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(got, vals, rtol=0, atol=1e-12)
    assert float(ssim_t(a, b)) == pytest.approx(vals.mean(), abs=1e-12)


def test_ssim_matches_torchmetrics_on_interior():
    """torchmetrics reflect-pads by 5 px and averages the full image; 3DGS zero-pads.

    Windows that lie fully inside the image see the same pixels in both, so the SSIM
    maps must agree there to float64 rounding; the border pixels differ by design.
    """
    tm = pytest.importorskip("torchmetrics.functional.image")
    a = _textured(40, 48, seed=5, dtype=torch.float64)
    b = (a + 0.08 * torch.randn(a.shape, generator=torch.Generator().manual_seed(6), dtype=torch.float64)).clamp(0, 1)
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    _, full = tm.structural_similarity_index_measure(
        x, y, gaussian_kernel=True, kernel_size=11, sigma=1.5, data_range=1.0, return_full_image=True
    )
    ours = ssim_map(x, y)
    assert full.shape == ours.shape
    diff = (ours[..., 5:-5, 5:-5] - full[..., 5:-5, 5:-5]).abs().max().item()
    assert diff < 1e-10, diff
    # border windows differ (zero vs reflect padding), so the full-image means are not equal
    assert (ours - full).abs().max().item() > 1e-4


def test_ssim_layouts_agree_and_decrease_with_noise():
    a = _textured(seed=7)
    g = torch.Generator().manual_seed(8)
    vals = []
    for s in (0.01, 0.03, 0.1, 0.3):
        b = (a + s * torch.randn(a.shape, generator=g)).clamp(0, 1)
        v = ssim(b, a)
        assert ssim(b.permute(2, 0, 1), a.permute(2, 0, 1)) == pytest.approx(v, abs=1e-6)
        assert float(ssim_t(b.permute(2, 0, 1)[None], a.permute(2, 0, 1)[None])) == pytest.approx(v, abs=1e-6)
        vals.append(v)
    assert all(p > q for p, q in zip(vals, vals[1:])), vals


def test_ssim_gradcheck():
    g = torch.Generator().manual_seed(9)
    x = torch.rand(1, 2, 7, 6, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 2, 7, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, q: ssim_t(p, q), (x, y))
    # (H, W, 3) layout too
    z = torch.rand(5, 6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.rand(5, 6, 3, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p: ssim_t(p, w), (z,))


def test_ssim_kernel_errors():
    with pytest.raises(ValueError, match="shapes differ"):
        ssim_t(torch.rand(8, 8, 3), torch.rand(8, 9, 3))
    with pytest.raises(ValueError, match="odd"):
        ssim_t(torch.rand(8, 8, 3), torch.rand(8, 8, 3), window_size=10)
    with pytest.raises(TypeError, match="floating"):
        ssim_t(torch.zeros(8, 8, 3, dtype=torch.uint8), torch.zeros(8, 8, 3, dtype=torch.uint8))


# ---------------------------------------------------------------- FLIP


def test_flip_identical_zero_and_grows_with_error():
    a = _textured(seed=10)
    assert flip(a, a.clone()) == 0.0
    g = torch.Generator().manual_seed(11)
    small = flip((a + 0.02 * torch.randn(a.shape, generator=g)).clamp(0, 1), a)
    large = flip((a + 0.2 * torch.randn(a.shape, generator=g)).clamp(0, 1), a)
    assert 0.0 < small < large <= 1.0, (small, large)


# ---------------------------------------------------------------- input validation


@pytest.mark.parametrize(
    "img,gt,match",
    [
        (torch.rand(8, 8, 3), torch.rand(8, 9, 3), "shapes differ"),
        (torch.rand(2, 3, 8, 8), torch.rand(2, 3, 8, 8), "one view at a time"),
        (torch.full((8, 8, 3), float("nan")), torch.rand(8, 8, 3), "NaN"),
        (torch.rand(8, 8, 3) + 1.5, torch.rand(8, 8, 3), "outside \\[0, 1\\]"),
        (torch.zeros(8, 8, 3, dtype=torch.uint8), torch.zeros(8, 8, 3, dtype=torch.uint8), "255"),
        (torch.rand(8, 8, 4), torch.rand(8, 8, 4), "3 colour channels"),
        ([1.0, 2.0], [1.0, 2.0], "torch.Tensor or numpy"),
    ],
)
def test_bad_inputs_raise_clear_errors(img, gt, match):
    for fn in (psnr, ssim, flip):
        with pytest.raises(MetricInputError, match=match):
            fn(img, gt)


# ---------------------------------------------------------------- LPIPS unavailable


def test_lpips_unavailable_with_empty_cache(tmp_path):
    a = _textured()
    for net in ("vgg", "alex"):
        m = LPIPSMetric(net, cache_dir=tmp_path)
        assert not m.available
        assert str(tmp_path) in m.reason and "dpges fetch-weights" in m.reason
        with pytest.raises(WeightsUnavailable):
            m(a, a)
    out = compute_metrics(a, a, cache_dir=tmp_path)
    assert out["psnr"] == math.inf and out["ssim"] == pytest.approx(1.0, abs=1e-6)
    for net in ("vgg", "alex"):
        assert out[f"lpips_{net}"] is None
        assert out[f"lpips_{net}_note"].startswith(f"unavailable: weights not found in {tmp_path}")
    assert "flip" not in out
    json.dumps(out, allow_nan=True)  # JSON-ready


def test_lpips_unavailable_when_cache_corrupt(tmp_path):
    (tmp_path / "vgg.pth").write_bytes(b"not a torch file")
    manifest = {"files": {"vgg.pth": {"sha256": "0" * 64}}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    m = LPIPSMetric("vgg", cache_dir=tmp_path)
    assert not m.available and "corrupt" in m.reason and "--force" in m.reason
    (tmp_path / "manifest.json").unlink()
    m = LPIPSMetric("vgg", cache_dir=tmp_path)
    assert not m.available and "manifest.json" in m.reason


def test_compute_metrics_with_flip(tmp_path):
    a, b = _textured(seed=12), _textured(seed=13)
    out = compute_metrics(a, b, lpips_nets=(), with_flip=True, cache_dir=tmp_path)
    assert set(out) == {"psnr", "ssim", "flip"}
    assert out["psnr"] == pytest.approx(psnr(a, b)) and out["flip"] > 0


def test_lpips_bad_net_name():
    with pytest.raises(ValueError, match="one of"):
        LPIPSMetric("squeeze")
