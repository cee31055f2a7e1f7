"""The scene representation: surfel and Gaussian parameter sets and the ``model.ply`` format.

No training logic lives here (docs/ARCHITECTURE.md, layer 2).
"""

from .params import (
    MAX_SH_DEGREE,
    RGB2SH,
    SB_PARAMS_PER_LOBE,
    SH2RGB,
    SH_C0,
    GaussianSet,
    Model,
    SceneError,
    SurfelSet,
    num_sh_coeffs,
    quat_to_rotmat,
    rgb_to_sh,
    sh_degree_from_coeffs,
    sh_to_rgb,
)
from .ply import SURFEL_OPACITY_OFFSET, SURFEL_SCALE2_PAD, load_ply, save_ply

__all__ = [
    "MAX_SH_DEGREE",
    "RGB2SH",
    "SB_PARAMS_PER_LOBE",
    "SH2RGB",
    "SH_C0",
    "SURFEL_OPACITY_OFFSET",
    "SURFEL_SCALE2_PAD",
    "GaussianSet",
    "Model",
    "SceneError",
    "SurfelSet",
    "load_ply",
    "num_sh_coeffs",
    "quat_to_rotmat",
    "rgb_to_sh",
    "save_ply",
    "sh_degree_from_coeffs",
    "sh_to_rgb",
]
