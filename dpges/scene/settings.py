"""Render settings that travel with a model: what every renderer needs beyond the primitives.

A ``model.ply`` written by dpges records them in one header comment (``comment dpges render
...``, see :func:`RenderSettings.to_comment`), so a file opened without its run folder renders
as it was trained: the differentiable renderer (``dpges.kernels``), the OpenGL renderer and the
browser viewer all read them from the model. The colour model (SH degree, spherical-beta lobe
count) is a property of the primitive sets themselves and is recorded with them.

Files without the comment:

* a GES-produced file (no ``comment dpges`` line at all, surfel rows present) renders in GES mode:
  one layer, w = 255 (:meth:`RenderSettings.ges`);
* a dpges file from before the comment existed takes the run's config.json (layers, w) when it
  is beside the file, the DP-GES defaults otherwise (``dpges.render.model``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Optional

from dpges.kernels.constants import (
    CUTOFF,
    FRUSTUM_CLAMP,
    GES_RIM_WEIGHT,
    MIP_FILTER,
    NEAR,
    NUM_LAYERS,
    RIM_WEIGHT,
)

from .params import SceneError

__all__ = ["RenderSettings", "COMMENT_PREFIX", "KINDS"]

COMMENT_PREFIX = "dpges render"

#: what a model is and which renderer draws it: dpges (surfels + Gaussians, depth peeling; every
#: renderer of the project), 3dgs (3D Gaussians only, sorted alpha blending: the ``3dgs`` baseline
#: mode), 2dgs (2D splats, sorted ray-splat 2DGS: the ``2dgs`` baseline mode).  The sorted kinds
#: render with the offline renderer only (eval, render); the OpenGL and browser viewers draw
#: DP-GES models, whose point is to need no sorting.
KINDS = ("dpges", "3dgs", "2dgs")


@dataclass(frozen=True)
class RenderSettings:
    """How a model is rendered (defaults: the paper's DP-GES model)."""

    num_layers: int = NUM_LAYERS
    """Peeled surfel layers K (1..4); GES mode: 1."""
    rim_weight: float = RIM_WEIGHT
    """Surfel opacity modulation w in A = min(1, w G); GES mode: 255 (opaque discs)."""
    near: float = NEAR
    """Near plane (view-space z) of surfel fragments and primitive centres."""
    cutoff: float = CUTOFF
    """Surfel quad radius (scaled units) and Gaussian screen radius (standard deviations)."""
    mip: float = MIP_FILTER
    """2D filter variance (px^2) added to every Gaussian's screen covariance."""
    clamp: float = FRUSTUM_CLAMP
    """Frustum clamp of the EWA Jacobian (x/z, y/z within +-clamp tan(fov/2))."""
    background: Optional[tuple[float, float, float]] = None
    """Linear RGB background the model was trained over (None: not recorded; viewers pick one)."""
    kind: str = "dpges"
    """What the model is and which renderer draws it (``KINDS``); recorded only when not dpges."""

    @classmethod
    def ges(cls, **kw) -> "RenderSettings":
        """GES's renderer: one layer of opaque surfels (w = 255)."""
        return cls(num_layers=1, rim_weight=GES_RIM_WEIGHT, **kw)

    def validate(self, where: str = "render settings") -> "RenderSettings":
        if self.kind not in KINDS:
            raise SceneError(f"{where}: kind must be one of {', '.join(KINDS)}, got {self.kind!r} "
                             "(a model from a newer dpges? upgrade dpges)")
        if not isinstance(self.num_layers, int) or not 1 <= self.num_layers <= 4:
            raise SceneError(f"{where}: num_layers must be 1..4, got {self.num_layers!r}")
        for name in ("rim_weight", "near", "cutoff", "clamp"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SceneError(f"{where}: {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.mip) and self.mip >= 0):
            raise SceneError(f"{where}: mip must be a finite number >= 0, got {self.mip!r}")
        if self.background is not None:
            bg = tuple(self.background)
            if len(bg) != 3 or not all(math.isfinite(c) for c in bg):
                raise SceneError(f"{where}: background must be 3 finite numbers, got {self.background!r}")
        return self

    def with_background(self, background) -> "RenderSettings":
        return replace(self, background=None if background is None else tuple(float(c) for c in background))

    # ---- the PLY header comment ----------------------------------------------------------
    def to_comment(self) -> str:
        """``dpges render num_layers 3 rim_weight 30 near 0.2 cutoff 3.4 mip 0.1 clamp 1.3
        background 1 1 1`` (``background none`` when not recorded); floats in repr form, so
        they read back exactly."""
        parts = [COMMENT_PREFIX]
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "background":
                parts += [f.name] + (["none"] if v is None else [repr(float(c)) for c in v])
            elif f.name == "kind":
                if v != "dpges":  # files of DP-GES models stay as older dpges versions wrote them
                    parts += [f.name, v]
            else:
                parts += [f.name, repr(v)]
        return " ".join(parts)

    @classmethod
    def from_comment(cls, comment: str, where: str) -> "RenderSettings":
        """Inverse of :meth:`to_comment`; unknown keys (from newer writers) are ignored."""
        words = comment[len(COMMENT_PREFIX):].split()
        known = {f.name for f in fields(cls)}
        values: dict = {}
        i = 0
        try:
            while i < len(words):
                key = words[i]
                if key == "background":
                    if i + 1 < len(words) and words[i + 1] == "none":
                        values["background"] = None
                        i += 2
                    else:
                        values["background"] = tuple(float(w) for w in words[i + 1:i + 4])
                        if len(values["background"]) != 3:
                            raise ValueError("background needs 3 values")
                        i += 4
                    continue
                if i + 1 >= len(words):
                    raise ValueError(f"{key} has no value")
                if key == "kind":
                    values[key] = words[i + 1]
                elif key in known:
                    values[key] = int(words[i + 1]) if key == "num_layers" else float(words[i + 1])
                i += 2
        except ValueError as e:
            raise SceneError(f"{where}: unreadable '{COMMENT_PREFIX}' header comment ({e}): {comment!r}; "
                             "the header was edited by hand — restore it or delete that comment line") from None
        return cls(**values).validate(where)
