"""The constants every DP-GES renderer shares: the one source (docs/METHOD.md, "Constants").

Python (the reference and the launchers of the compiled kernels) imports them from here; the
GLSL shaders get them as ``#define`` lines generated from this module when they are compiled
(:func:`glsl_defines`); the two C++ headers that keep literal copies (``csrc/dpges_common.h``
``kMinAlpha``, ``csrc/colour_math.h`` ``kSBBeta``) are checked against this module by
``tests/test_constants.py``.
"""

from __future__ import annotations

import math

__all__ = ["MIN_ALPHA", "SUPPORT_R2", "CUTOFF", "MIP_FILTER", "FRUSTUM_CLAMP", "NEAR", "RIM_WEIGHT",
           "NUM_LAYERS", "GES_RIM_WEIGHT", "SB_BETA", "SH_C0", "SH_C1", "SH_C2", "SH_C3", "glsl_defines"]

MIN_ALPHA = 1.0 / 255.0
"""Alpha / surfel-support threshold (GES, 2DGS, 3DGS): a surfel fragment needs G >= 1/255, a
Gaussian pixel alpha >= 1/255."""

SUPPORT_R2 = 2.0 * math.log(255.0)
"""u^2 + v^2 at the surfel support edge G = 1/255 (radius ~3.33 in scaled units)."""

CUTOFF = 3.4
"""Local radius of a surfel's screen quad, and a Gaussian's screen radius in standard deviations."""

MIP_FILTER = 0.1
"""Variance (px^2) of the 2D filter added to a Gaussian's screen covariance (GES kernel_size)."""

FRUSTUM_CLAMP = 1.3
"""x/z, y/z are clamped to +-1.3 tan(fov/2) in the EWA Jacobian."""

NEAR = 0.2
"""Near plane (view-space z) of surfel fragments and primitive centres."""

RIM_WEIGHT = 30.0
"""DP-GES surfel opacity modulation w in A = min(1, w G)."""

NUM_LAYERS = 3
"""DP-GES peeled surfel layers K."""

GES_RIM_WEIGHT = 255.0
"""w of the GES baseline: with w = 255 every fragment inside the support is opaque."""

SB_BETA = 10.0 * math.log(2.0)
"""Softplus sharpness of the spherical-beta lobe colour (DBS): raw 0 -> ln 2 / beta = 0.1."""

# Real SH basis constants as used by 3DGS / GES / DBS (facts, not code).
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def glsl_defines() -> str:
    """``#define`` lines of every constant above, for the GLSL sources (GL 3.3 and GLSL ES 3.00)."""

    def f(x: float) -> str:
        return repr(float(x))

    lines = {
        "DP_MIN_ALPHA": f(MIN_ALPHA), "DP_SUPPORT_R2": f(SUPPORT_R2), "DP_CUTOFF": f(CUTOFF),
        "DP_MIP_FILTER": f(MIP_FILTER), "DP_FRUSTUM_CLAMP": f(FRUSTUM_CLAMP), "DP_SB_BETA": f(SB_BETA),
        "DP_SH_C0": f(SH_C0), "DP_SH_C1": f(SH_C1),
    }
    lines.update({f"DP_SH_C2_{i}": f(c) for i, c in enumerate(SH_C2)})
    lines.update({f"DP_SH_C3_{i}": f(c) for i, c in enumerate(SH_C3)})
    return "".join(f"#define {k} {v}\n" for k, v in lines.items())
