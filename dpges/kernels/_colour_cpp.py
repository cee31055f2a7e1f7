"""Compiled (C++17/OpenMP) SH / spherical-beta colour with a hand-written backward.

Same contract as :func:`dpges.kernels.colour.sh_colour` and :func:`~dpges.kernels.colour.sb_colour`
(METHOD.md §2.3); the maths is in ``csrc/colour_math.h``, the launcher in ``csrc/colour.cpp``
(extension ``dpges_colour``).  Why compiled: the reference builds one (N,3) temporary per SH
term, and their backward zero-fills (N,16,3) slices 16 times; at 100k primitives that cost more
than the rasterizers.  Inputs are assumed validated by the public functions.

Gradients: sh (zero for coefficients above the active degree), sb, dirs.

``colour_at_cpp`` (:func:`dpges.kernels.colour.colour_at`) also does the view directions and reads
the DC and higher SH coefficients from the trainers' two leaves: no (N,16,3) concatenation and no
normalise + its backward as separate torch ops (~1-3 ms of a training iteration at 25-50k primitives).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._build import EXTENSIONS

__all__ = ["colour_cpp", "colour_at_cpp", "EXT"]

EXT = ("dpges_colour", EXTENSIONS["dpges_colour"])


class _ColourFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sh, sb, dirs, ext, degree, clamp):
        sh_c, dirs_c = sh.contiguous(), dirs.contiguous()
        sb_c = sb.contiguous() if sb is not None else sh.new_empty(0)
        ctx.ext, ctx.opts, ctx.has_sb = ext, (degree, clamp), sb is not None
        ctx.save_for_backward(sh_c, sb_c, dirs_c)
        return ext.colour_forward(sh_c, sb_c, dirs_c, degree, clamp)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        sh, sb, dirs = ctx.saved_tensors
        degree, clamp = ctx.opts
        d_sh, d_sb, d_dirs = ctx.ext.colour_backward(sh, sb, dirs, degree, clamp, g.contiguous())
        return d_sh, (d_sb if ctx.has_sb else None), d_dirs, None, None, None


def colour_cpp(ext, sh: Tensor, sb: Tensor | None, dirs: Tensor, degree: int, clamp: bool) -> Tensor:
    """(N,3) colours: SH colour when ``sb`` is None, else spherical-beta colour (always clamped)."""
    return _ColourFn.apply(sh, sb, dirs, ext, int(degree), bool(clamp or sb is not None))


class _ColourAtFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, sh_dc, sh_rest, sb, campos, ext, degree, clamp, stash):
        args = (means.contiguous(), campos.contiguous(), sh_dc.contiguous(),
                sh_rest.contiguous() if sh_rest is not None else means.new_empty(0),
                sb.contiguous() if sb is not None else means.new_empty(0))
        ctx.ext, ctx.opts, ctx.has = ext, (degree, clamp), (sh_rest is not None, sb is not None)
        # the spherical-beta lobe terms go to the backward instead of being evaluated twice
        out, terms = ext.colour_at_forward(*args, degree, clamp, stash)
        ctx.save_for_backward(*args, terms)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        degree, clamp = ctx.opts
        *args, terms = ctx.saved_tensors
        d_dc, d_rest, d_sb, d_means = ctx.ext.colour_at_backward(*args, degree, clamp, g.contiguous(), terms)
        has_rest, has_sb = ctx.has
        return d_means, d_dc, (d_rest if has_rest else None), (d_sb if has_sb else None), None, None, None, None, None


def colour_at_cpp(ext, means: Tensor, campos: Tensor, sh_dc: Tensor, sh_rest: Tensor | None, sb: Tensor | None,
                  degree: int, clamp: bool) -> Tensor:
    """(N,3) colours seen from ``campos`` (view directions computed inside; SH split into
    ``sh_dc`` and ``sh_rest``, or all in ``sh_dc`` when ``sh_rest`` is None); gradients in
    means, sh_dc, sh_rest and sb (``campos`` is a constant: the caller sends a camera that needs a
    gradient to the reference)."""
    # Decided here: inside Function.forward grad mode is off and needs_input_grad ignores no_grad().
    stash = sb is not None and torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (means, sh_dc, sh_rest, sb))
    return _ColourAtFn.apply(means, sh_dc, sh_rest, sb, campos, ext, int(degree), bool(clamp or sb is not None),
                             stash)
