"""Compiled (C++17/OpenMP) DP-GES surfel peel with a hand-written backward.

Same contract as :func:`dpges.kernels.peel.surfel_peel` (METHOD.md §4.1-4.2, §5.1 S3, §5.2 S3'); the
maths is in ``csrc/peel_math.h`` and the tile launcher in ``csrc/peel_splat.cpp``
(extension ``dpges_peel_splat``).  Inputs are assumed validated by the public function.

Forward: 16x16 tiles, a (z, id)-ordered k-buffer per pixel (exactly order-independent).
Backward: per pixel, only the <= K stored layer ids are revisited; (u, v, G, z) are recomputed
from the transmats (bitwise equal to the forward), the composite is differentiated with the
back-to-front recursions of ``peel_composite_backward``, and per-surfel gradients are reduced
deterministically (per (surfel, tile) partial sums added in tile order).

Gradients: transmats, colours, normals (with ``return_maps``) and background.  eps, means2d,
radii and the discrete outputs (ids, depths, depths_adj, d_cull, n_layers) get none.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._build import load_extension
from .peel import EXT, PeelOutput

__all__ = ["surfel_peel_cpp"]


def _empty_like(t: Tensor) -> Tensor:
    return t.new_empty(0)


def _grad_or_empty(g: Tensor | None, ref: Tensor) -> Tensor:
    return _empty_like(ref) if g is None else g.contiguous()


class _SurfelPeelFn(torch.autograd.Function):
    """Inputs: transmats, colours, normals (or None), background, eps, means2d, radii, valid, then
    the non-tensor options.  Outputs: the ten PeelOutput tensors (depth/normal empty when off)."""

    @staticmethod
    def forward(ctx, transmats, colours, normals, background, eps, means2d, radii, valid, ext, W, H, K, w, near,
                maps):
        nrm = normals if normals is not None else _empty_like(transmats)
        outs = ext.peel_forward(transmats, colours, eps, means2d, radii, valid, nrm, background, W, H, K, w, near,
                                maps)
        color, trans, alphas, ids, depths, dadj, dcull, nl, depth, normal, le, tp, te, ep, pp = outs
        ctx.ext = ext
        ctx.opts = (W, H, K, w, near)
        ctx.has_normals = normals is not None
        ctx.save_for_backward(transmats, colours, nrm, background, ids, le, nl, tp, te, ep, pp)
        ctx.mark_non_differentiable(ids, depths, dadj, dcull, nl)
        ctx.set_materialize_grads(False)
        return color, trans, alphas, ids, depths, dadj, dcull, nl, depth, normal

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_color, g_trans, g_alphas, _g_ids, _g_depths, _g_dadj, _g_dcull, _g_nl, g_depth, g_normal):
        transmats, colours, nrm, background, ids, le, nl, tp, te, ep, pp = ctx.saved_tensors
        W, H, K, w, near = ctx.opts
        ref = transmats
        d_M, d_col, d_nrm, d_bg = ctx.ext.peel_backward(
            transmats, colours, nrm, background, ids, le, nl, tp, te, ep, pp, W, H, K, w, near,
            _grad_or_empty(g_color, ref), _grad_or_empty(g_trans, ref), _grad_or_empty(g_alphas, ref),
            _grad_or_empty(g_depth if (g_depth is not None and g_depth.numel()) else None, ref),
            _grad_or_empty(g_normal if (g_normal is not None and g_normal.numel()) else None, ref),
        )
        return (d_M, d_col, d_nrm if ctx.has_normals else None, d_bg,
                None, None, None, None, None, None, None, None, None, None, None)


def surfel_peel_cpp(*args, **kwargs) -> PeelOutput:
    """Compiled :func:`~dpges.kernels.peel.surfel_peel`.

    Call as ``surfel_peel_cpp(transmats, colours, eps, means2d, radii, valid, width, height, *,
    background, num_layers=3, w=30.0, near=0.2, normals=None, return_maps=False, ext=None)``;
    the extension (``torch.ops.dpges_peel_splat``) may also be given as a leading positional argument
    (``surfel_peel_cpp(ext, transmats, ...)``).  ``ext=None`` loads ``dpges_peel_splat``.
    Shapes and formulas: :class:`~dpges.kernels.peel.PeelOutput`.
    """
    if args and not isinstance(args[0], Tensor):
        kwargs["ext"] = args[0]
        args = args[1:]
    return _surfel_peel_cpp(*args, **kwargs)


def _surfel_peel_cpp(transmats: Tensor, colours: Tensor, eps: Tensor, means2d: Tensor, radii: Tensor,
                     valid: Tensor, width: int, height: int, *, background: Tensor, num_layers: int = 3,
                     w: float = 30.0, near: float = 0.2, normals: Tensor | None = None, return_maps: bool = False,
                     ext=None) -> PeelOutput:
    if ext is None:
        ext = load_extension(*EXT)
    dt = transmats.dtype
    # Contiguity / dtype copies happen outside the Function so autograd maps the gradients back.
    transmats = transmats.contiguous()
    colours = colours.contiguous()
    background = background.contiguous()
    if normals is not None:
        normals = normals.contiguous()
    eps_c = eps.detach().to(dt).contiguous()
    m2 = means2d.detach().to(dt).contiguous()
    rad = radii.detach().to(dt).contiguous()
    val = valid.to(torch.bool).contiguous()
    outs = _SurfelPeelFn.apply(transmats, colours, normals if return_maps else None, background, eps_c, m2, rad,
                               val, ext, int(width), int(height), int(num_layers), float(w), float(near),
                               bool(return_maps))
    color, trans, alphas, ids, depths, dadj, dcull, nl, depth, normal = outs
    return PeelOutput(
        color=color, trans=trans, alphas=alphas, ids=ids, depths=depths, depths_adj=dadj, d_cull=dcull,
        n_layers=nl,
        depth=depth if return_maps else None,
        normal=normal if (return_maps and normals is not None) else None,
    )
