"""Image-quality metrics: PSNR, SSIM, LPIPS (VGG and AlexNet) and FLIP.

All functions take one view at a time: ``img`` (the render) and ``gt`` (the reference)
of the same shape, (H, W, 3) (the dpges layout) or (3, H, W) / (1, 3, H, W), as torch
tensors or numpy arrays, float RGB in [0, 1]. Values outside [0, 1] or non-finite values
are an error (clamp renders first, as 3DGS does before computing metrics): LPIPS and
LDR-FLIP are only defined on that range, and a silent clamp would hide a bug.
Dataset numbers are the mean of the per-view values (3DGS/GES protocol), which is why
batches are refused rather than pooled.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from dpges.eval.lpips_weights import NETS, WeightsUnavailable, default_cache_dir, load_lpips
from dpges.kernels.ssim import ssim as _ssim_tensor

__all__ = [
    "MetricInputError",
    "LPIPSMetric",
    "compute_metrics",
    "flip",
    "psnr",
    "ssim",
]


class MetricInputError(ValueError):
    """The images given to a metric have the wrong shape, dtype or values."""


def _as_hwc(x: Any, name: str) -> Tensor:
    """Convert one image to a float (H, W, 3) tensor, validating layout and range."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, Tensor):
        raise MetricInputError(f"{name} must be a torch.Tensor or numpy array, got {type(x).__name__}")
    if not x.is_floating_point():
        raise MetricInputError(
            f"{name} must be float RGB in [0, 1], got dtype {x.dtype} (divide 8-bit images by 255)"
        )
    if x.dim() == 4:
        if x.shape[0] != 1:
            raise MetricInputError(
                f"{name} is a batch of {x.shape[0]} images; metrics take one view at a time "
                "(the dataset score is the mean of per-view scores)"
            )
        x = x[0]
    if x.dim() != 3:
        raise MetricInputError(f"{name} must be (H, W, 3), (3, H, W) or (1, 3, H, W); got {tuple(x.shape)}")
    if x.shape[-1] != 3 and x.shape[0] == 3:
        x = x.permute(1, 2, 0)
    if x.shape[-1] != 3:
        raise MetricInputError(f"{name} must have 3 colour channels; got shape {tuple(x.shape)}")
    if x.shape[0] < 1 or x.shape[1] < 1:
        raise MetricInputError(f"{name} is empty: shape {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise MetricInputError(f"{name} contains NaN or inf")
    lo, hi = float(x.min()), float(x.max())
    if lo < 0.0 or hi > 1.0:
        raise MetricInputError(f"{name} has values in [{lo:g}, {hi:g}], outside [0, 1]; clamp renders first")
    return x


def _pair(img: Any, gt: Any) -> tuple[Tensor, Tensor]:
    a = _as_hwc(img, "img")
    b = _as_hwc(gt, "gt")
    if a.shape != b.shape:
        raise MetricInputError(f"img and gt shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    if b.device != a.device:
        b = b.to(a.device)
    return a, b


def psnr(img: Any, gt: Any) -> float:
    """Peak signal-to-noise ratio in dB for data range 1.

    PSNR = 10 log10(1 / MSE), MSE = mean over all pixels and channels of (img - gt)^2,
    accumulated in float64. Identical images give ``math.inf`` (MSE = 0), not a large
    finite number; callers averaging over views should decide how to treat it.
    """
    a, b = _pair(img, gt)
    mse = float(((a.double() - b.double()) ** 2).mean())
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(1.0 / mse)


def ssim(img: Any, gt: Any) -> float:
    """Mean SSIM, 3DGS implementation (11x11 Gaussian window, sigma 1.5, zero padding).

    See :mod:`dpges.kernels.ssim` for the formula. Computed in float32 as 3DGS does.
    """
    a, b = _pair(img, gt)
    with torch.no_grad():
        return float(_ssim_tensor(a.float(), b.float()))


def flip(img: Any, gt: Any) -> float:
    """Mean LDR-FLIP error (``flip_evaluator.evaluate(gt, img, "LDR")``), 0 = identical.

    Inputs are taken as sRGB-encoded display values (FLIP's LDR default), which is what
    dpges images are: float copies of the 8-bit PNG values with no decoding. Default
    viewing conditions: 67 pixels per degree (0.7 m from a 0.7 m wide 4K monitor).
    """
    a, b = _pair(img, gt)
    try:
        import flip_evaluator
    except ImportError as e:
        raise RuntimeError(f"FLIP needs the flip-evaluator package ({e}); pip install flip-evaluator") from e
    ref = np.ascontiguousarray(b.detach().cpu().numpy().astype(np.float32))
    test = np.ascontiguousarray(a.detach().cpu().numpy().astype(np.float32))
    _, mean, _ = flip_evaluator.evaluate(ref, test, "LDR", applyMagma=False)
    return float(mean)


_CONVENTION = {
    "vgg": "inputs in [0,1] passed without rescaling (3DGS/GES convention, as lpipsPyTorch)",
    "alex": "inputs rescaled to [-1,1] (lpips package convention)",
}

_NET_CACHE: dict[tuple[str, str], Any] = {}
_NET_LOCK = threading.Lock()


class LPIPSMetric:
    """LPIPS v0.1 with the VGG16 or AlexNet backbone, or a clear reason why not.

    ``net="vgg"`` feeds images in [0, 1] unchanged, as 3DGS/GES (lpipsPyTorch) do for
    their published numbers; ``net="alex"`` rescales to [-1, 1] as the ``lpips`` package
    expects. ``convention`` states which, for reports. When the converted backbone
    weights are absent, ``available`` is False and ``reason`` says why; calling then
    raises WeightsUnavailable (a value is never made up). Networks are built once per
    (net, cache folder) and shared; they run on the device of the input.
    """

    def __init__(self, net: str = "vgg", cache_dir: Path | str | None = None):
        if net not in NETS:
            raise ValueError(f"LPIPS net must be one of {NETS}, got {net!r}")
        self.net = net
        self.convention = _CONVENTION[net]
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        self._model = None
        self.reason = ""
        key = (net, str(self.cache_dir.resolve()))
        with _NET_LOCK:
            model = _NET_CACHE.get(key)
            if model is None:
                try:
                    model = load_lpips(net, self.cache_dir)
                except WeightsUnavailable as e:
                    self.reason = e.reason
                else:
                    _NET_CACHE[key] = model
        self._model = model
        self.available = model is not None

    @property
    def model(self):
        """The shared ``lpips.LPIPS`` module (None when unavailable)."""
        return self._model

    def __call__(self, img: Any, gt: Any) -> float:
        """LPIPS distance (lower is better) between one render and its reference."""
        if self._model is None:
            raise WeightsUnavailable(self.reason)
        a, b = _pair(img, gt)
        x = a.float().permute(2, 0, 1).unsqueeze(0)
        y = b.float().permute(2, 0, 1).unsqueeze(0)
        with _NET_LOCK:
            model = self._model
            if next(model.parameters()).device != x.device:
                model = model.to(x.device)  # moves the shared module in place
        with torch.no_grad():
            d = model(x, y, normalize=(self.net == "alex"))
        return float(d.reshape(()))


def compute_metrics(
    img: Any,
    gt: Any,
    lpips_nets: Sequence[str] = ("vgg", "alex"),
    with_flip: bool = False,
    cache_dir: Path | str | None = None,
) -> dict[str, Any]:
    """All per-view metrics as a JSON-ready dict.

    Keys: "psnr" (float, inf when identical), "ssim"; per LPIPS net "lpips_<net>"
    (float, or None when unavailable) and "lpips_<net>_note" (the input convention, or
    "unavailable: <reason>"); "flip" when ``with_flip`` (about 0.5 s for 640x480).
    """
    a, b = _pair(img, gt)
    out: dict[str, Any] = {"psnr": psnr(a, b), "ssim": ssim(a, b)}
    for net in lpips_nets:
        m = LPIPSMetric(net, cache_dir)
        if m.available:
            out[f"lpips_{net}"] = m(a, b)
            out[f"lpips_{net}_note"] = m.convention
        else:
            out[f"lpips_{net}"] = None
            out[f"lpips_{net}_note"] = f"unavailable: {m.reason}"
    if with_flip:
        out["flip"] = flip(a, b)
    return out
