"""Hand-over between stages: colour-model conversion (METHOD.md §8.1, §8.2, §12-A16).

* SH -> SB (DP-GES Full): keep the SH DC as the SB base colour (DBS uses SH degree 0 for the
  base), add K lobes initialised as DBS does (θ ~ U[0, π], φ ~ U[0, 2π], b̃ = 0) with raw lobe
  colour ``lobe_rgb`` (−0.5 for primitives coming from 2DGS so that softplus_β ≈ 0.004 and the
  colour does not shift; METHOD.md §8.1).
* SB -> SH (Base / GES modes): drop the lobes, zero-pad SH to the requested degree.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from dpges.scene.params import num_sh_coeffs


def sb_lobes_init(n: int, lobes: int, lobe_rgb: float, *, generator: torch.Generator | None = None,
                  dtype=torch.float32, device="cpu") -> torch.Tensor:
    """(n, lobes, 6) raw SB lobes: rgb = lobe_rgb, θ ~ U[0, π], φ ~ U[0, 2π], b̃ = 0."""
    sb = torch.zeros((n, lobes, 6), dtype=dtype)
    sb[..., 0:3] = lobe_rgb
    sb[..., 3] = torch.rand((n, lobes), generator=generator, dtype=dtype) * math.pi
    sb[..., 4] = torch.rand((n, lobes), generator=generator, dtype=dtype) * 2 * math.pi
    return sb.to(device)


def to_colour_model(prims, colour: str, *, sh_degree: int, lobes: int = 2, lobe_rgb: float = -0.5,
                    generator: torch.Generator | None = None):
    """Return a copy of a GaussianSet/SurfelSet using ``colour`` ("sh" of ``sh_degree`` or "sb")."""
    n = len(prims)
    if colour == "sb":
        sh = prims.sh[:, :1].clone()  # base colour: SH degree 0 (DBS default)
        sb = prims.sb
        if sb is None or sb.shape[1] != lobes:
            sb = sb_lobes_init(n, lobes, lobe_rgb, generator=generator, dtype=prims.means.dtype,
                               device=prims.means.device)
        return dataclasses.replace(prims, sh=sh, sb=sb)
    if colour == "sh":
        c = num_sh_coeffs(sh_degree)
        sh = prims.sh[:, :c]
        if sh.shape[1] < c:
            sh = torch.cat([sh, sh.new_zeros((n, c - sh.shape[1], 3))], 1)
        return dataclasses.replace(prims, sh=sh.clone(), sb=None)
    raise ValueError(f"unknown colour model {colour!r}")
