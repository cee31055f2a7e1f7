"""GPU packing of the primitive sets: one float32 row of vec4s per primitive, the layout the
OpenGL renderer and the browser viewer upload as per-instance vertex attributes.

The activations happen here, once, on the CPU (docs/METHOD.md): quaternion -> rotation, exp of
the log scales, the opacity activation, and for spherical beta the lobe unit vectors, exponents
and softplus colours. A shader evaluates only what depends on the camera.

Surfel row (``a_g0..a_g2``, then the colour block)::

    a_g0 = (p.xyz, eps)          centre, depth margin
    a_g1 = (t_u.xyz, 0)          scaled tangent axis s_u R[:,0]
    a_g2 = (t_v.xyz, 0)          scaled tangent axis s_v R[:,1]

Gaussian row::

    a_g0 = (p.xyz, sigma)        centre, activated peak opacity
    a_g1 = q / |q|               unit quaternion (w, x, y, z)
    a_g2 = (s.xyz, 0)            activated scales exp(log_scales)

(the vertex stage forms the covariance R diag(s)^2 R^T: a quaternion and scales keep their
precision as half floats in the web format, a covariance of a small Gaussian would not).

Colour block (both kinds): SH channel-major, ``n_sh_vec4 = ceil((D+1)^2 / 4)`` vec4s per
channel (``a_c0..``: r coefficients 0-3, 4-7, ..., then g, then b; zero padded), then for
each spherical-beta lobe k two vec4s ``(mu_k.xyz, e_k)`` and ``(rho_k.rgb, 0)``. WebGL2
guarantees 16 vertex attributes; :func:`attribute_count` says how many a set needs and
:data:`MAX_LOBES` which colour models the shaders draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dpges.kernels.constants import SB_BETA

from .params import GaussianSet, SceneError, SurfelSet

__all__ = ["PackedSet", "pack_surfels", "pack_gaussians", "attribute_count", "check_colour_layout", "MAX_ATTRIBUTES",
           "MAX_LOBES"]

MAX_ATTRIBUTES = 16
"""Vertex attributes every GL 3.3 and WebGL2 implementation offers (the renderer uses no other)."""

GEOMETRY_VEC4 = 3


@dataclass
class PackedSet:
    """One primitive set packed for the GPU."""

    data: np.ndarray
    """(N, 4 * vec4s) float32, C-contiguous: the per-instance vertex buffer."""
    sh_degree: int
    """SH degree D of the colour."""
    sb_lobes: int
    """Spherical-beta lobes K (0 = SH colour)."""

    @property
    def count(self) -> int:
        return int(self.data.shape[0])

    @property
    def n_sh_vec4(self) -> int:
        return math.ceil((self.sh_degree + 1) ** 2 / 4)

    @property
    def vec4s(self) -> int:
        return GEOMETRY_VEC4 + 3 * self.n_sh_vec4 + 2 * self.sb_lobes

    def attribute_names(self) -> list[str]:
        """``a_g0..a_g2`` then ``a_c0..a_c{n-1}``: the shader's input names in buffer order."""
        return [f"a_g{i}" for i in range(GEOMETRY_VEC4)] + [f"a_c{i}" for i in range(self.vec4s - GEOMETRY_VEC4)]


def attribute_count(sh_degree: int, sb_lobes: int) -> int:
    """Vertex attributes a set of this colour model needs (3 geometry + colour block)."""
    return GEOMETRY_VEC4 + 3 * math.ceil((sh_degree + 1) ** 2 / 4) + 2 * sb_lobes


#: The colour layouts the shaders evaluate (``render/shaders/colour.glsl``): SH degree -> most
#: spherical-beta lobes. Degree 0-1: 4 lobes; degree 2: 2; degree 3: none (16 attributes).
MAX_LOBES = {0: 4, 1: 4, 2: 2, 3: 0}


def check_colour_layout(sh_degree: int, sb_lobes: int, what: str = "set") -> None:
    """SceneError unless the real-time renderers can draw this colour model."""
    if sh_degree not in MAX_LOBES or not 0 <= sb_lobes <= MAX_LOBES[sh_degree]:
        raise SceneError(
            f"{what}: SH degree {sh_degree} with {sb_lobes} spherical-beta lobes is not drawable by the real-time "
            f"renderer (it has {MAX_ATTRIBUTES} vertex attributes: at most 4 lobes over SH degree <= 1, "
            "2 over degree 2, none over degree 3)")


def _colour_block(prims) -> np.ndarray:
    n = len(prims)
    deg, lobes = prims.sh_degree, prims.sb_lobes
    check_colour_layout(deg, lobes, prims._KIND)
    n_coef = (deg + 1) ** 2
    nv = math.ceil(n_coef / 4)
    sh = prims.sh.detach().to("cpu", torch.float32)
    chan = torch.zeros(n, 3, 4 * nv)
    chan[:, :, :n_coef] = sh.transpose(1, 2)  # (N, 3, C): channel-major
    parts = [chan.reshape(n, 3 * 4 * nv)]
    if lobes:
        sb = prims.sb.detach().to("cpu", torch.float32)
        theta, phi = sb[..., 3], sb[..., 4]
        st = torch.sin(theta)
        mu = torch.stack([st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)], -1)
        e = 4.0 * torch.exp(sb[..., 5:6])
        rho = F.softplus(sb[..., 0:3], beta=SB_BETA)
        lobe = torch.cat([mu, e, rho, torch.zeros(n, lobes, 1)], -1)  # (N, K, 8)
        parts.append(lobe.reshape(n, 8 * lobes))
    return torch.cat(parts, 1).numpy()


def pack_surfels(surfels: SurfelSet) -> PackedSet:
    """Surfel rows (module doc). eps is the recorded depth margin."""
    with torch.no_grad():
        s = surfels.detach().to("cpu", torch.float32)
        n = len(s)
        t_u, t_v = s.tangent_axes()
        z = torch.zeros(n, 1)
        geom = torch.cat([s.means, s.eps[:, None], t_u, z, t_v, z], 1).numpy()
        data = np.ascontiguousarray(np.concatenate([geom, _colour_block(s)], 1), dtype=np.float32)
    return PackedSet(data=data, sh_degree=s.sh_degree, sb_lobes=s.sb_lobes)


def pack_gaussians(gaussians: GaussianSet) -> PackedSet:
    """Gaussian rows (module doc): unit quaternion, activated scales and opacity."""
    with torch.no_grad():
        g = gaussians.detach().to("cpu", torch.float32)
        n = len(g)
        z = torch.zeros(n, 1)
        geom = torch.cat([g.means, g.opacities()[:, None], g.rotations(), g.scales(), z], 1).numpy()
        data = np.ascontiguousarray(np.concatenate([geom, _colour_block(g)], 1), dtype=np.float32)
    return PackedSet(data=data, sh_degree=g.sh_degree, sb_lobes=g.sb_lobes)
