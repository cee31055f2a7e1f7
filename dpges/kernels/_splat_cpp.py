"""Compiled (C++17/OpenMP) transmittance-modulated sort-free Gaussian splat, hand-written backward.

Same contract as :func:`dpges.kernels.splat.gaussian_splat` (METHOD.md §4.3, §5.1 G3, §5.2 G3'); the
maths is in ``csrc/splat_math.h`` and the tile launcher in ``csrc/peel_splat.cpp`` (extension
``dpges_peel_splat``).  Inputs are assumed validated by the public function.

Forward and backward traverse 16x16 tiles; inside a tile each Gaussian visits only the pixels of
its box (SIMD over 8-pixel row chunks), per-pixel sums are kept in tile-local arrays, and
per-Gaussian gradients are reduced deterministically (per (Gaussian, tile) partial sums added in
tile order), so results do not depend on the thread count.  With ``return_score`` the forward
makes a second pass over the tile to evaluate max_ch|c| alpha t_s / (1 + W_G).  When a gradient
will be needed the forward also returns its per-call precompute (per-entry Gaussian constants in
tile order and the rows' column ranges, ~13 MB on a trained lego view), which the backward reuses
instead of computing it again (same values; 15 % of the backward).

Gradients: means2d, conics, opacities, colours, and trans (all K+1 channels, dL/dT_m +=
alpha (c . dL/dC_G + dL/dW_G)) unless ``trans_grad=False``.  depths, radii, depths_adj, d_cull
get none (discrete decisions).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._build import load_extension
from .peel import EXT
from .splat import SplatOutput

__all__ = ["gaussian_splat_cpp"]


class _GaussianSplatFn(torch.autograd.Function):
    """Inputs: means2d, conics, opacities, colours, trans, depths, radii, valid, depths_adj, d_cull,
    ext, trans_grad, return_score.  Outputs: color (H,W,3), weight (H,W), score (M,) or empty."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colours, trans, depths, radii, valid, dadj, dcull, ext, trans_grad,
                want_score):
        # keep: the per-call precompute goes to the backward, which would otherwise redo it
        keep = any(ctx.needs_input_grad[:5])
        color, weight, score, tp, te, ep, pp, pre_e, pre_c = ext.splat_forward(
            means2d, conics, opacities, colours, depths, radii, valid, trans, dadj, dcull, want_score, keep)
        ctx.ext = ext
        ctx.trans_grad = trans_grad
        ctx.save_for_backward(means2d, conics, opacities, colours, trans, depths, radii, valid, dadj, dcull, tp, te, ep,
                              pp, pre_e, pre_c)
        ctx.mark_non_differentiable(score)
        ctx.set_materialize_grads(False)
        return color, weight, score

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_color, g_weight, _g_score):
        means2d, conics, opacities, colours, trans, depths, radii, valid, dadj, dcull, tp, te, ep, pp, pre_e, pre_c = \
            ctx.saved_tensors
        e = means2d.new_empty(0)
        gc = e if g_color is None else g_color.contiguous()
        gw = e if g_weight is None else g_weight.contiguous()
        want_trans = ctx.trans_grad and ctx.needs_input_grad[4]
        d_mn, d_cn, d_op, d_col, d_tr = ctx.ext.splat_backward(means2d, conics, opacities, colours, depths, radii,
                                                               valid, trans, dadj, dcull, tp, te, ep, pp, gc, gw,
                                                               want_trans, pre_e, pre_c)
        return (d_mn, d_cn, d_op, d_col, d_tr if want_trans else None,
                None, None, None, None, None, None, None, None)


def gaussian_splat_cpp(*args, **kwargs) -> SplatOutput:
    """Compiled :func:`~dpges.kernels.splat.gaussian_splat`.

    Call as ``gaussian_splat_cpp(means2d, conics, opacities, colours, depths, radii, valid, trans,
    depths_adj, d_cull, *, trans_grad=True, return_score=False, ext=None)``; the extension
    may also be given as a leading positional argument.  ``ext=None`` loads ``dpges_peel_splat``.
    Shapes and formulas: :class:`~dpges.kernels.splat.SplatOutput`.
    """
    if args and not isinstance(args[0], Tensor):
        kwargs["ext"] = args[0]
        args = args[1:]
    return _gaussian_splat_cpp(*args, **kwargs)


def _gaussian_splat_cpp(means2d: Tensor, conics: Tensor, opacities: Tensor, colours: Tensor, depths: Tensor,
                        radii: Tensor, valid: Tensor, trans: Tensor, depths_adj: Tensor, d_cull: Tensor, *,
                        trans_grad: bool = True, return_score: bool = False, ext=None) -> SplatOutput:
    if ext is None:
        ext = load_extension(*EXT)
    dt = means2d.dtype
    if not trans_grad:
        trans = trans.detach()
    color, weight, score = _GaussianSplatFn.apply(
        means2d.contiguous(), conics.contiguous(), opacities.contiguous(), colours.contiguous(), trans.contiguous(),
        depths.detach().to(dt).contiguous(), radii.detach().to(dt).contiguous(), valid.to(torch.bool).contiguous(),
        depths_adj.detach().to(dt).contiguous(), d_cull.detach().to(dt).contiguous(), ext, bool(trans_grad),
        bool(return_score),
    )
    return SplatOutput(color=color, weight=weight, score=score if return_score else None)
