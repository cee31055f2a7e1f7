"""Compiled (C++17/OpenMP) surfel and Gaussian projection with a hand-written backward.

Same contract as :func:`dpges.kernels.projection.project_surfels` and
:func:`~dpges.kernels.projection.project_gaussians` (METHOD.md §2.1, §2.2); the per-primitive maths
is in ``csrc/projection_math.h``, the launcher in ``csrc/projection.cpp`` (extension
``dpges_projection``).  Why compiled: the reference is dozens of small (N,)-sized torch ops per
call and more in its autograd backward; at 3k surfels + 20k Gaussians that cost ~20 ms of an
~80 ms training render (compiled: ~4 ms, one thread).  Inputs are assumed validated by the
public functions.

Gradients: means, quats, scales (and opacities for Gaussians), from every differentiable output
(surfels: transmats, depths, means2d, normals; Gaussians: means2d, conics, opacities, depths).
viewmat and K get none: the public functions use this path only when neither requires grad.
radii and valid are non-differentiable.  Invalid primitives output zeros and get zero gradients.
The backward of the opacity compensation coef = sqrt(det0 / (det1 + 1e-6) + 1e-6) uses a closed
form of d(det0 / (det1 + 1e-6)) that does not cancel; the reference's chain rule loses ~7 digits
on Gaussians much larger than the filter (so there the two agree to ~1e-9 in float64, and in
float32 the compiled gradient is the accurate one).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._build import EXTENSIONS

__all__ = ["EXT", "project_surfels_cpp", "project_gaussians_cpp"]

EXT = ("dpges_projection", EXTENSIONS["dpges_projection"])


def _g(t: Tensor | None, like: Tensor) -> Tensor:
    """An upstream gradient for the kernel: contiguous, or empty for "no gradient" (zero)."""
    return like.new_empty(0) if t is None else t.contiguous()


class _SurfelsFn(torch.autograd.Function):
    """Inputs: means, quats, scales, viewmat, K, ext, width, height, near, qd2.
    Outputs: transmats (N,3,3), depths (N,), means2d (N,2), radii (N,2), normals (N,3), valid (N,),
    flip (N,) (normal negated; kept for the backward)."""

    @staticmethod
    def forward(ctx, means, quats, scales, viewmat, K, ext, width, height, near, qd2):
        M, depths, m2, radii, normals, valid, flip = ext.surfels_forward(means, quats, scales, viewmat, K, width,
                                                                         height, near, qd2)
        ctx.ext = ext
        ctx.save_for_backward(means, quats, scales, viewmat, K, valid, flip)
        ctx.mark_non_differentiable(radii, valid, flip)
        ctx.set_materialize_grads(False)
        return M, depths, m2, radii, normals, valid, flip

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_M, g_depths, g_m2, _g_radii, g_normals, _g_valid, _g_flip):
        means, quats, scales, viewmat, K, valid, flip = ctx.saved_tensors
        d_means, d_quats, d_scales = ctx.ext.surfels_backward(
            means, quats, scales, viewmat, K, valid, flip, _g(g_M, means), _g(g_depths, means), _g(g_m2, means),
            _g(g_normals, means))
        return d_means, d_quats, d_scales, None, None, None, None, None, None, None


class _GaussiansFn(torch.autograd.Function):
    """Inputs: means, quats, scales, opacities, viewmat, K, ext, opts (width, height, near, cutoff,
    has_mip, mip, lim_x, lim_y).  Outputs: means2d (M,2), conics (M,3), opacities (M,), depths (M,),
    radii (M,), valid (M,)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, ext, opts):
        m2, conics, opac, depths, radii, valid = ext.gaussians_forward(means, quats, scales, opacities, viewmat, K,
                                                                       *opts)
        ctx.ext, ctx.opts = ext, opts
        ctx.save_for_backward(means, quats, scales, opacities, viewmat, K, valid)
        ctx.mark_non_differentiable(radii, valid)
        ctx.set_materialize_grads(False)
        return m2, conics, opac, depths, radii, valid

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_m2, g_conics, g_opac, g_depths, _g_radii, _g_valid):
        means, quats, scales, opacities, viewmat, K, valid = ctx.saved_tensors
        d_means, d_quats, d_scales, d_opac = ctx.ext.gaussians_backward(
            means, quats, scales, opacities, viewmat, K, valid, *ctx.opts, _g(g_m2, means), _g(g_conics, means),
            _g(g_opac, means), _g(g_depths, means))
        return d_means, d_quats, d_scales, d_opac, None, None, None, None


def project_surfels_cpp(ext, means: Tensor, quats: Tensor, scales: Tensor, viewmat: Tensor, K: Tensor, width: int,
                        height: int, near: float, cutoff: float):
    """Compiled surfel projection; returns the fields of
    :class:`~dpges.kernels.projection.SurfelProjection` as a tuple
    ``(transmats, depths, means2d, radii, normals, valid)``.

    ``qd2 = -1/cutoff^2`` is formed in Python double, as the reference does before casting it to
    the tensor dtype.
    """
    M, depths, m2, radii, normals, valid, _flip = _SurfelsFn.apply(
        means.contiguous(), quats.contiguous(), scales.contiguous(), viewmat.detach().contiguous(),
        K.detach().contiguous(), ext, int(width), int(height), float(near), -1.0 / (cutoff * cutoff))
    return M, depths, m2, radii, normals, valid


def project_gaussians_cpp(ext, means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmat: Tensor,
                          K: Tensor, width: int, height: int, near: float, mip: float | None, cutoff: float,
                          clamp: float):
    """Compiled Gaussian projection; returns the fields of
    :class:`~dpges.kernels.projection.GaussianProjection` as a tuple
    ``(means2d, conics, opacities, depths, radii, valid)``.

    The Jacobian clamp limits lim = clamp * W / (2 fx) are formed in Python double exactly as
    the reference does (``float(fx)`` of the tensor entry).
    """
    lim_x = clamp * width / (2.0 * float(K[0, 0]))
    lim_y = clamp * height / (2.0 * float(K[1, 1]))
    opts = (int(width), int(height), float(near), float(cutoff), mip is not None,
            0.0 if mip is None else float(mip), lim_x, lim_y)
    return _GaussiansFn.apply(means.contiguous(), quats.contiguous(), scales.contiguous(), opacities.contiguous(),
                              viewmat.detach().contiguous(), K.detach().contiguous(), ext, opts)
