"""Colour and depth of a model from any camera (what ``dpges bench popping`` warps with).

``rgbd_renderer(opened)`` dispatches on the kind of model; each kind's maker returns
``draw(camera, background=None) -> (rgb (H,W,3) float32 tensor, not clamped; depth (H,W) float32
tensor, view-space z, 0 where empty)``.

* DP-GES models (every model dpges opens today, GES-mode files included: they render with the
  same renderer, one layer and w = 255): the differentiable renderer with
  ``RenderOptions.return_maps``.  The depth is the depth of what the pixel shows, the surfels'
  D_s = Σ A_k T_{k−1} D_k / max(1 − T_K, 1e-6) where they cover the pixel (1 − T_K > 0.5, as
  ``dpges render --maps`` and ``dpges mesh``), else 0: the renderer output (RenderOutput) has no
  Gaussian depth, so pixels that only Gaussians cover have no depth and never count as seen.
* the sorted baselines (kinds 3dgs, 2dgs): their own rasterizer (``dpges.kernels.sorted_render``),
  the expected (3DGS) or median (2DGS) depth where alpha > 0.5.
"""

from __future__ import annotations

from typing import Callable

import torch

__all__ = ["rgbd_renderer"]


def _dpges_rgbd(opened, backend: str) -> Callable:
    from .offline import COVERED, model_params, options_from_settings, render_view

    params = model_params(opened.model, "cpu")
    opts = options_from_settings(opened.settings, backend)
    opts.return_maps = True

    def draw(camera, background=None):
        out = render_view(params, camera, opts, background=background)
        cover = 1.0 - out.peel.trans[..., -1]
        depth = torch.where(cover > COVERED, out.peel.depth, torch.zeros_like(out.peel.depth))
        return out.color.float(), depth.float()

    return draw


def _sorted_rgbd(opened, backend: str) -> Callable:
    """The sorted baselines (kinds 3dgs, 2dgs): their own rasterizer; depth = the expected (3dgs) or
    median (2dgs) depth where the splats cover the pixel (alpha > COVERED, the surfels' rule), else 0."""
    from dpges.kernels.sorted_render import render_sorted

    from .offline import COVERED

    g = opened.model.gaussians.to("cpu").activated()
    kind = opened.settings.kind

    @torch.no_grad()
    def draw(camera, background=None):
        bg = torch.tensor(background if background is not None else camera.background, dtype=torch.float32)
        color, depth, alpha = render_sorted(kind, g, camera.viewmat("cpu"), camera.K_tensor("cpu"), camera.width,
                                            camera.height, bg, backend=backend)
        return color.float(), torch.where(alpha > COVERED, depth, torch.zeros_like(depth)).float()

    return draw


#: model kind -> maker(opened, backend) -> draw
_MAKERS: dict[str, Callable] = {"dpges": _dpges_rgbd, "3dgs": _sorted_rgbd, "2dgs": _sorted_rgbd}


def rgbd_renderer(opened, backend: str = "auto") -> Callable:
    """``draw(camera, background=None) -> (rgb, depth)`` for an :class:`~dpges.render.model.OpenedModel`
    (see the module docstring); ``backend``: the rasterizer implementation (auto, cpp, torch)."""
    kind = getattr(opened.settings, "kind", "dpges")
    maker = _MAKERS.get(kind)
    if maker is None:
        from dpges.scene.params import SceneError

        raise SceneError(f"{opened.path}: no colour + depth renderer for models of kind {kind!r} "
                         f"(known: {', '.join(_MAKERS)})")
    return maker(opened, backend)
