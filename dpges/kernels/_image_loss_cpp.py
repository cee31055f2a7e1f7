"""Compiled L1 + SSIM of a rendered image against its ground truth, with the gradient in the render.

Same values as ``dpges.train.losses.l1`` and :func:`dpges.kernels.ssim.ssim` (3DGS window, zero
padding, mean over pixels and channels); the maths and its gradient are written out in
``csrc/image_loss.cpp`` (extension ``dpges_image_loss``).  Why compiled: the reference is ~40 torch
ops forward and backward on (H, W, 3) images, ~8 ms of every training iteration at 200x200.
The forward also computes d SSIM / d img (training always back-propagates), so the backward is one
scale-and-add.  Inputs are assumed validated by :func:`dpges.kernels.ssim.l1_ssim`.

Also stage A's normal-consistency loss against the depth-derived normal
(:func:`dpges.kernels.geometry.normal_consistency_from_depth`, ~15 torch ops and their backward,
~3 ms of every stage-A iteration at 200x200 before it was compiled), the same way: the forward
returns the gradients, the backward scales them.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._build import EXTENSIONS

__all__ = ["l1_ssim_cpp", "normal_consistency_cpp", "EXT"]

EXT = ("dpges_image_loss", EXTENSIONS["dpges_image_loss"])


class _L1SSIMFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, img, gt, window, ext):
        x, y = img.contiguous(), gt.contiguous()
        l1, s, d_ssim = ext.l1_ssim_forward(x, y, window, bool(ctx.needs_input_grad[0]))
        ctx.ext = ext
        ctx.save_for_backward(x, y, d_ssim)
        return l1, s

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_l1, g_ssim):
        x, y, d_ssim = ctx.saved_tensors
        a = 0.0 if g_l1 is None else float(g_l1)
        b = 0.0 if g_ssim is None else float(g_ssim)
        return ctx.ext.l1_ssim_backward(x, y, d_ssim, a, b), None, None, None


def l1_ssim_cpp(ext, img: Tensor, gt: Tensor, window: Tensor) -> tuple[Tensor, Tensor]:
    """(mean |img − gt|, mean SSIM), 0-dim, for (H, W, C) images; ``window`` the 1-D Gaussian (K,)
    in img's dtype.  Differentiable in ``img`` only (``gt`` is the ground truth)."""
    return _L1SSIMFn.apply(img, gt, window, ext)


class _NormalConsistencyFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, normal, depth, weight, viewmat, K, ext, want):
        loss, g_n, g_d = ext.normal_consistency_forward(normal.contiguous(), depth.contiguous(),
                                                        weight.contiguous(), viewmat, K, want)
        ctx.save_for_backward(g_n, g_d)
        return loss

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        g_n, g_d = ctx.saved_tensors
        return g_n * g, g_d * g, None, None, None, None, None


def normal_consistency_cpp(ext, normal: Tensor, depth: Tensor, weight: Tensor, viewmat: Tensor, K: Tensor) -> Tensor:
    """0-dim mean_x (1 - weight(x) normal(x) . V(depth)(x)) (the maths: ``csrc/image_loss.cpp``);
    differentiable in ``normal`` and ``depth``; ``weight`` and the camera are constants."""
    # decided here: inside Function.forward grad mode is off and needs_input_grad ignores no_grad()
    want = torch.is_grad_enabled() and (normal.requires_grad or depth.requires_grad)
    return _NormalConsistencyFn.apply(normal, depth, weight, viewmat, K, ext, bool(want))
