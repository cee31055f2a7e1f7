"""View-dependent colour: real spherical harmonics (3DGS convention) and spherical beta (DBS).

``eval_sh`` and the ``backend="torch"`` paths are the pure-PyTorch reference, differentiable by
autograd (including the view-direction -> position term when ``dirs`` comes from
:func:`view_dirs`). ``sh_colour`` / ``sb_colour`` with ``backend="auto"`` run the compiled kernel
(``_colour_cpp.py``, ``csrc/colour_math.h``) on CPU tensors. Spec §2.3.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ._build import resolve_backend
from ._colour_cpp import EXT, colour_at_cpp, colour_cpp
from .constants import SB_BETA, SH_C0, SH_C1, SH_C2, SH_C3  # the one source of these constants
from .validate import KernelInputError, check_count, check_same, check_tensor

__all__ = ["view_dirs", "eval_sh", "sh_colour", "sb_colour", "colour_at", "SH_C0", "rgb_to_sh", "sh_to_rgb"]


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """DC coefficient giving colour ``rgb`` (before the +0.5): (rgb - 0.5) / C0."""
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(dc: Tensor) -> Tensor:
    """Inverse of :func:`rgb_to_sh`."""
    return dc * SH_C0 + 0.5


def view_dirs(means: Tensor, campos: Tensor) -> Tensor:
    """Unit view directions v = normalize(p - campos).

    Args:
        means: (N,3) primitive centres.  campos: (3,) camera centre in world space.
    Returns:
        (N,3).
    """
    check_tensor("means", means, (None, 3))
    check_tensor("campos", campos, (3,))
    return F.normalize(means - campos, dim=-1)


def _check_sh(sh: Tensor, dirs: Tensor, degree: int) -> None:
    check_tensor("sh", sh, (None, None, 3))
    check_tensor("dirs", dirs, (None, 3))
    check_count("dirs", dirs, sh.shape[0], "primitives in sh")
    check_same([("sh", sh), ("dirs", dirs)])
    if isinstance(degree, bool) or not isinstance(degree, int) or not 0 <= degree <= 3:
        raise KernelInputError(f"SH degree must be an int in 0..3, got {degree!r}")
    need = (degree + 1) ** 2
    if sh.shape[1] < need:
        raise KernelInputError(f"sh has {sh.shape[1]} coefficients per channel; degree {degree} needs {need}")


def eval_sh(sh: Tensor, dirs: Tensor, degree: int) -> Tensor:
    """Sum_{l <= degree} Sum_m Y_lm(v) k_lm (3DGS basis and sign convention, no +0.5).

    Args:
        sh: (N, C, 3) coefficients with C >= (degree+1)^2 (extra ones, for a not yet active
            degree, are ignored).
        dirs: (N,3) unit view directions.
        degree: active degree 0..3.
    Returns:
        (N,3).
    """
    _check_sh(sh, dirs, degree)
    res = SH_C0 * sh[:, 0]
    if degree == 0:
        return res
    x, y, z = (dirs[:, i : i + 1] for i in range(3))
    res = res - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
    if degree == 1:
        return res
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    res = (
        res
        + SH_C2[0] * xy * sh[:, 4]
        + SH_C2[1] * yz * sh[:, 5]
        + SH_C2[2] * (2.0 * zz - xx - yy) * sh[:, 6]
        + SH_C2[3] * xz * sh[:, 7]
        + SH_C2[4] * (xx - yy) * sh[:, 8]
    )
    if degree == 2:
        return res
    res = (
        res
        + SH_C3[0] * y * (3.0 * xx - yy) * sh[:, 9]
        + SH_C3[1] * xy * z * sh[:, 10]
        + SH_C3[2] * y * (4.0 * zz - xx - yy) * sh[:, 11]
        + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[:, 12]
        + SH_C3[4] * x * (4.0 * zz - xx - yy) * sh[:, 13]
        + SH_C3[5] * z * (xx - yy) * sh[:, 14]
        + SH_C3[6] * x * (xx - 3.0 * yy) * sh[:, 15]
    )
    return res


def sh_colour(sh: Tensor, dirs: Tensor, degree: int, clamp: bool = True, backend: str = "auto") -> Tensor:
    """c(v) = max(0, 0.5 + eval_sh) (METHOD.md §2.3; clamp at 0 per §12-A17).

    Args:
        sh: (N,C,3).  dirs: (N,3).  degree: 0..3.  clamp: clamp at 0 (default, A17).
        backend: auto | cpp | torch (see ``dpges.kernels._build.resolve_backend``).
    Returns:
        (N,3).
    """
    _check_sh(sh, dirs, degree)
    kind, ext = resolve_backend(backend, sh, dirs, ext=EXT)
    if kind == "cpp":
        return colour_cpp(ext, sh, None, dirs, degree, clamp)
    c = 0.5 + eval_sh(sh, dirs, degree)
    return torch.clamp(c, min=0.0) if clamp else c


def sb_colour(sh: Tensor, sb: Tensor, dirs: Tensor, sh_degree: int = 0, backend: str = "auto") -> Tensor:
    """Spherical-beta colour (DBS, METHOD.md §2.3).

    Args:
        sh: (N,C,3) SH part (DBS default degree 0: DC only).
        sb: (N,L,6) raw lobe parameters (r, g, b, theta, phi, b~) per lobe (L = 2 in DBS).
        dirs: (N,3) unit view directions.
        sh_degree: active SH degree of the base colour.
        backend: auto | cpp | torch.
    Returns:
        (N,3) c(v) = max(0, c0(v) + Sum_k rho_k max(0, v . mu_k)^{e_k}), with
        c0 = max(0, 0.5 + SH(v)), mu_k = (sin th cos ph, sin th sin ph, cos th),
        rho_k = softplus_beta(rgb_k) (beta = 10 ln 2), e_k = 4 exp(b~_k).
    """
    check_tensor("sb", sb, (None, None, 6))
    check_count("sb", sb, sh.shape[0], "primitives in sh")
    check_same([("sh", sh), ("sb", sb)])
    _check_sh(sh, dirs, sh_degree)
    kind, ext = resolve_backend(backend, sh, sb, dirs, ext=EXT)
    if kind == "cpp":
        return colour_cpp(ext, sh, sb, dirs, sh_degree, True)
    c0 = sh_colour(sh, dirs, sh_degree, clamp=True, backend="torch")
    rgb, theta, phi, bt = sb[..., 0:3], sb[..., 3], sb[..., 4], sb[..., 5]
    st = torch.sin(theta)
    mu = torch.stack([st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)], dim=-1)  # (N,L,3)
    rho = F.softplus(rgb, beta=SB_BETA)
    e = 4.0 * torch.exp(bt)
    cosang = (mu * dirs[:, None, :]).sum(-1)
    # max(0, x)^e written as exp(e ln x) on x > 0 only: pow(0, e)'s gradient w.r.t. e is 0 * log 0.
    pos = cosang > 0
    xs = torch.where(pos, cosang, torch.ones_like(cosang))
    lobe = torch.where(pos, torch.exp(e * torch.log(xs)), torch.zeros_like(cosang))
    return torch.clamp(c0 + (rho * lobe[..., None]).sum(1), min=0.0)


def colour_at(means: Tensor, campos: Tensor, sh_dc: Tensor, sh_rest: Tensor | None, degree: int,
              sb: Tensor | None = None, clamp: bool = True, backend: str = "auto") -> Tensor:
    """Colour of every primitive seen from ``campos``: ``sh_colour`` (or ``sb_colour`` when ``sb``
    is given) of the coefficients [sh_dc | sh_rest] in the direction ``view_dirs(means, campos)``.

    The one call the renderers and trainers make.  The compiled kernel computes the directions
    and reads the two coefficient leaves in place (no concatenated copy, no separate normalise);
    the torch backend is exactly that composition of the functions above.

    Args:
        means: (N,3).  campos: (3,) camera centre.
        sh_dc: (N,1,3) DC coefficients, or (N,C,3) all of them when ``sh_rest`` is None.
        sh_rest: (N,R,3) coefficients 1..R, or None.
        degree: active SH degree (needs 1 + R >= (degree+1)^2).
        sb: (N,L,6) spherical-beta lobes, or None (SH colour).
        clamp: clamp the SH colour at 0 (always clamped with sb).
    Returns:
        (N,3), differentiable in means (through the view direction), sh_dc, sh_rest and sb; a
        ``campos`` that requires grad goes to the reference, which differentiates it.
    """
    check_tensor("means", means, (None, 3))
    check_tensor("campos", campos, (3,))
    if sh_rest is not None and sh_rest.shape[1] == 0:
        sh_rest = None
    if sh_rest is not None:
        check_tensor("sh_dc", sh_dc, (means.shape[0], 1, 3))
        check_tensor("sh_rest", sh_rest, (means.shape[0], None, 3))
    else:
        check_tensor("sh_dc", sh_dc, (means.shape[0], None, 3))
    n_coeffs = sh_dc.shape[1] + (sh_rest.shape[1] if sh_rest is not None else 0)
    if isinstance(degree, bool) or not isinstance(degree, int) or not 0 <= degree <= 3:
        raise KernelInputError(f"SH degree must be an int in 0..3, got {degree!r}")
    if n_coeffs < (degree + 1) ** 2:
        raise KernelInputError(f"sh has {n_coeffs} coefficients per channel; degree {degree} needs {(degree + 1) ** 2}")
    if sb is not None:
        check_tensor("sb", sb, (means.shape[0], None, 6))
    tensors = [("means", means), ("campos", campos), ("sh_dc", sh_dc)]
    tensors += [(n, t) for n, t in (("sh_rest", sh_rest), ("sb", sb)) if t is not None]
    check_same(tensors)
    kind, ext = resolve_backend(backend, *(t for _, t in tensors), ext=EXT)
    if kind == "cpp" and not campos.requires_grad:  # the kernel has no camera gradient (as projection's rule)
        return colour_at_cpp(ext, means, campos, sh_dc, sh_rest, sb, degree, clamp)
    sh = torch.cat([sh_dc, sh_rest], 1) if sh_rest is not None else sh_dc
    dirs = view_dirs(means, campos)
    if sb is None:
        return sh_colour(sh, dirs, degree, clamp=clamp, backend="torch")
    return sb_colour(sh, sb, dirs, sh_degree=degree, backend="torch")
