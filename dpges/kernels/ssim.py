"""Differentiable SSIM with the 3DGS window (11x11 Gaussian, sigma 1.5).

This lives in the kernels layer because training uses ``1 - ssim`` as a loss
(L_rgb = 0.8 L1 + 0.2 (1 - SSIM)) and ``dpges.train`` may not import ``dpges.eval``;
``dpges.eval.metrics`` reuses it for reporting.

Formula (Wang et al. 2004), per pixel and channel, with local statistics taken by a
normalised Gaussian window w (``window_size`` x ``window_size``, std ``sigma``)::

    mu_x = w * x,   sigma_x^2 = w * x^2 - mu_x^2,   sigma_xy = w * (x y) - mu_x mu_y
    SSIM = ((2 mu_x mu_y + C1) (2 sigma_xy + C2)) / ((mu_x^2 + mu_y^2 + C1) (sigma_x^2 + sigma_y^2 + C2))

with C1 = 0.01^2 and C2 = 0.03^2 (data range 1). The choices follow the 3DGS/GES
``utils/loss_utils.py`` SSIM exactly so that numbers compare with published ones:
``conv2d`` with ``padding = window_size // 2`` (zero padding, output the same size as
the input), one window per channel (``groups = channels``), no clamping of the
variances, and the mean over every pixel and channel (border windows included).
NaNs and infinities in the inputs propagate into the result (no check here, because a
check would force a device synchronisation in every training step).

:func:`l1_ssim` gives the training loss's two image terms, mean |x − y| and mean SSIM, in one
call: compiled (``csrc/image_loss.cpp``, forward and gradient in one pass) on CPU tensors in the
dpges layout, this module's reference otherwise.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import Tensor

from ._build import resolve_backend

__all__ = ["ssim", "ssim_map", "gaussian_window", "l1_ssim"]

C1 = 0.01**2
C2 = 0.03**2


@functools.lru_cache(maxsize=16)
def _window_1d(window_size: int, sigma: float) -> Tensor:
    x = torch.arange(window_size, dtype=torch.float64) - (window_size // 2)
    g = torch.exp(-(x * x) / (2.0 * sigma * sigma))
    return g / g.sum()


def window_1d(window_size: int = 11, sigma: float = 1.5) -> Tensor:
    """The normalised 1D Gaussian g of the separable window (validated arguments), float64."""
    if not isinstance(window_size, int) or window_size < 1 or window_size % 2 == 0:
        raise ValueError(f"window_size must be a positive odd integer, got {window_size!r}")
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")
    return _window_1d(window_size, float(sigma))


def gaussian_window(
    window_size: int = 11,
    sigma: float = 1.5,
    channels: int = 3,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Separable normalised Gaussian window as a depthwise conv weight.

    Returns a (channels, 1, window_size, window_size) tensor, g g^T with
    g[i] = exp(-(i - window_size//2)^2 / (2 sigma^2)) / sum(...); it sums to 1.
    """
    g = window_1d(window_size, sigma)
    w2 = torch.outer(g, g)
    return w2.to(dtype=dtype, device=device).expand(channels, 1, window_size, window_size).contiguous()


def _to_bchw(t: Tensor, name: str) -> Tensor:
    """(H, W, C) [C = 3, the dpges image layout], (C, H, W) or (B, C, H, W) -> (B, C, H, W).

    A 3-D tensor whose last dimension is 3 is read as (H, W, 3); any other 3-D tensor as
    (C, H, W) (the 3DGS call ``ssim(image, gt)`` on (3, H, W) tensors).
    """
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if t.dim() == 4:
        return t
    if t.dim() == 3:
        if t.shape[-1] == 3:
            return t.permute(2, 0, 1).unsqueeze(0)
        return t.unsqueeze(0)
    raise ValueError(
        f"{name} must have shape (H, W, 3), (C, H, W) or (B, C, H, W); got {tuple(t.shape)}"
    )


def ssim_map(img: Tensor, gt: Tensor, window_size: int = 11, sigma: float = 1.5) -> Tensor:
    """Per-pixel SSIM map.

    Args:
        img, gt: images of the same shape, (H, W, 3), (C, H, W) or (B, C, H, W), float,
            values nominally in [0, 1] (C1, C2 assume data range 1).
        window_size, sigma: Gaussian window (3DGS: 11, 1.5).

    Returns:
        (B, C, H, W) SSIM map (B = 1 for unbatched input), differentiable in both inputs.
    """
    if img.shape != gt.shape:
        raise ValueError(f"ssim: img and gt shapes differ: {tuple(img.shape)} vs {tuple(gt.shape)}")
    x = _to_bchw(img, "img")
    y = _to_bchw(gt, "gt")
    if x.dtype != y.dtype:
        y = y.to(x.dtype)
    c = x.shape[1]
    pad = window_size // 2
    # The 2D Gaussian window is the outer product of the 1D one, and zero padding commutes with
    # the split, so two 1D convolutions give the 3DGS 11x11 result at ~1/5 of the cost; the
    # five local statistics are blurred in one grouped call.
    g = window_1d(window_size, sigma).to(dtype=x.dtype, device=x.device)
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 5C, H, W)
    k = stack.shape[1]
    blurred = F.conv2d(stack, g.view(1, 1, 1, -1).expand(k, 1, 1, window_size), padding=(0, pad), groups=k)
    blurred = F.conv2d(blurred, g.view(1, 1, -1, 1).expand(k, 1, window_size, 1), padding=(pad, 0), groups=k)
    mu_x, mu_y, e_xx, e_yy, e_xy = blurred.split(c, dim=1)
    mu_x2 = mu_x * mu_x
    mu_y2 = mu_y * mu_y
    mu_xy = mu_x * mu_y
    sigma_x2 = e_xx - mu_x2
    sigma_y2 = e_yy - mu_y2
    sigma_xy = e_xy - mu_xy
    num = (2.0 * mu_xy + C1) * (2.0 * sigma_xy + C2)
    den = (mu_x2 + mu_y2 + C1) * (sigma_x2 + sigma_y2 + C2)
    return num / den


def ssim(img: Tensor, gt: Tensor, window_size: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM over all pixels, channels (and batch items): a 0-dim differentiable tensor.

    Shapes as :func:`ssim_map`. For a batch this is the mean over the whole batch, as the
    3DGS loss computes it; evaluation averages per view (see ``dpges.eval.metrics``).
    """
    return ssim_map(img, gt, window_size, sigma).mean()


def l1_ssim(img: Tensor, gt: Tensor, window_size: int = 11, sigma: float = 1.5,
            backend: str = "auto") -> tuple[Tensor, Tensor]:
    """``(mean |img − gt|, mean SSIM)`` as 0-dim tensors: the two image terms of the training loss.

    Args:
        img: (H, W, 3) rendered image (the dpges layout), float.
        gt: ground truth of the same shape and dtype.
        window_size, sigma: SSIM's Gaussian window (3DGS: 11, 1.5).
        backend: auto | cpp | torch (``dpges.kernels._build.resolve_backend``).  The compiled op
            differentiates in ``img`` only; a ``gt`` that requires grad, another layout or another
            device uses the reference (``backend="cpp"`` then raises).

    The compiled op's means are sums in double, so its values differ from the reference in the
    last float32 bits (tests/test_image_loss_cpp.py bounds the difference).
    """
    if img.shape != gt.shape:
        raise ValueError(f"l1_ssim: img and gt shapes differ: {tuple(img.shape)} vs {tuple(gt.shape)}")
    fits = (img.dim() == 3 and img.shape[-1] == 3 and img.is_floating_point() and gt.dtype == img.dtype
            and not gt.requires_grad)
    if backend == "cpp" and not fits:
        raise ValueError("l1_ssim: the compiled op takes (H, W, 3) float images of one dtype and no gradient "
                         "in gt; use backend='torch' or 'auto'")
    if fits:
        from ._image_loss_cpp import EXT, l1_ssim_cpp

        kind, ext = resolve_backend(backend, img, gt, ext=EXT)
        if kind == "cpp":
            g = window_1d(window_size, sigma).to(dtype=img.dtype)
            return l1_ssim_cpp(ext, img, gt, g)
    elif backend not in ("auto", "torch"):
        raise ValueError(f"backend must be 'auto', 'cpp' or 'torch', got {backend!r}")
    return (img - gt).abs().mean(), ssim(img, gt, window_size, sigma)
