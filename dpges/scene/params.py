"""Raw (optimisable) parameter sets for surfels and 3D Gaussians, with their activations.

Everything here is plain torch; nothing depends on a device or on training logic. The
conventions follow the spec (§2.1-2.3) and GES/3DGS so files and formulas carry over:

* quaternions are stored raw and unnormalised, real part first: q = (w, x, y, z);
  the activation is ``q / |q|`` (``torch.nn.functional.normalize``);
* scales are stored as logs, activation ``exp``;
* SH coefficients are stored as ``(N, (D+1)^2, 3)`` with the DC term at index 0
  (3DGS convention, colour = 0.5 + sum_lm Y_lm(v) k_lm, so DC = (rgb - 0.5) / C0);
* spherical-beta (SB) lobes, when used, are ``(N, K, 6)`` raw ``(r, g, b, theta, phi, beta~)``
  (DBS layout: rho_k = softplus_beta(rgb), mu_k from (theta, phi), exponent 4 exp(beta~));
* Gaussian opacity has two activations: ``"sigmoid"`` during the initialisation stages and
  ``"linear"`` (clamp at 0, i.e. ReLU) in the joint stage, as GES does (METHOD.md §2.2);
* surfels have no opacity parameter (their alpha is min(1, w G)); they carry a depth
  margin ``eps`` (N,) in view-depth units that is computed, not optimised (METHOD.md §6).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Optional

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "SH_C0",
    "MAX_SH_DEGREE",
    "SB_PARAMS_PER_LOBE",
    "SceneError",
    "GaussianSet",
    "SurfelSet",
    "Model",
    "quat_to_rotmat",
    "rgb_to_sh",
    "sh_to_rgb",
    "RGB2SH",
    "SH2RGB",
    "num_sh_coeffs",
    "sh_degree_from_coeffs",
]

from dpges.kernels.colour import SH_C0, rgb_to_sh, sh_to_rgb  # noqa: E402  (one copy of the SH constants)
from dpges.kernels.projection import quat_to_rotmat as _kernel_quat_to_rotmat  # noqa: E402
from dpges.kernels.composite import GaussianParams, SurfelParams  # noqa: E402

MAX_SH_DEGREE = 3
"""Highest SH degree the GES file layout (45 ``f_rest`` values) can hold."""

SB_PARAMS_PER_LOBE = 6
"""Raw parameters per spherical-beta lobe: r, g, b, theta, phi, beta~."""

if TYPE_CHECKING:  # the settings module imports SceneError from here
    from .settings import RenderSettings

OPACITY_ACTIVATIONS = ("sigmoid", "linear")


class SceneError(ValueError):
    """A parameter set or a model file is inconsistent; the message names the field or file."""


# --------------------------------------------------------------------------------------
# small maths helpers
# --------------------------------------------------------------------------------------


RGB2SH = rgb_to_sh
SH2RGB = sh_to_rgb


def num_sh_coeffs(degree: int) -> int:
    """(D+1)^2 coefficients per channel for SH degree D."""
    return (int(degree) + 1) ** 2


def sh_degree_from_coeffs(n_coeffs: int) -> int:
    """Inverse of :func:`num_sh_coeffs`; raises SceneError unless n is 1, 4, 9 or 16."""
    for d in range(MAX_SH_DEGREE + 1):
        if num_sh_coeffs(d) == n_coeffs:
            return d
    raise SceneError(
        f"sh: {n_coeffs} coefficients per channel is not (D+1)^2 for a degree D in 0..{MAX_SH_DEGREE}"
    )


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) from raw quaternions (..., 4) (w, x, y, z), normalised first.

    The formula lives in :func:`dpges.kernels.projection.quat_to_rotmat` (one copy for the
    renderer and the scene); this wrapper adds the shape check with a SceneError.
    """
    if q.shape[-1] != 4:
        raise SceneError(f"quats: last dimension must be 4 (w, x, y, z), got shape {tuple(q.shape)}")
    return _kernel_quat_to_rotmat(q)


# --------------------------------------------------------------------------------------
# shared machinery for both primitive kinds
# --------------------------------------------------------------------------------------


def _all_finite(t: Tensor) -> bool:
    """True if no NaN/inf. NaN and inf always make the sum non-finite, so a finite sum proves
    it (about 10x cheaper than isfinite().all()); an overflowing sum falls back to the full test."""
    t = t.detach()
    if bool(torch.isfinite(t.sum())):
        return True
    return bool(torch.isfinite(t).all())


def _first_bad_row(t: Tensor) -> int:
    bad = ~torch.isfinite(t.reshape(t.shape[0], -1)).all(dim=1)
    return int(torch.nonzero(bad)[0, 0])


class _PrimitiveSet:
    """Per-row tensor bookkeeping shared by GaussianSet and SurfelSet.

    Subclasses list their per-primitive tensor fields in ``_ROW_FIELDS`` (name -> trailing
    shape, ``None`` entries are checked separately) and the optimisable ones in ``_OPT_FIELDS``.
    """

    _ROW_FIELDS: ClassVar[tuple[str, ...]] = ()
    _OPT_FIELDS: ClassVar[tuple[str, ...]] = ()
    _SCALE_DIMS: ClassVar[int] = 3
    _KIND: ClassVar[str] = ""

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    sh: Tensor
    sb: Tensor | None

    # ---- sizes and modes -----------------------------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """SH degree D, from sh.shape[1] = (D+1)^2."""
        return sh_degree_from_coeffs(int(self.sh.shape[1]))

    @property
    def sb_lobes(self) -> int:
        """Number K of spherical-beta lobes (0 when the colour is SH only)."""
        return 0 if self.sb is None else int(self.sb.shape[1])

    @property
    def colour_mode(self) -> str:
        """``"sb"`` when spherical-beta lobes are present, else ``"sh"``."""
        return "sh" if self.sb is None else "sb"

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    # ---- activations -----------------------------------------------------------------
    def scales(self) -> Tensor:
        """Activated scales exp(log_scales): (N, 3) for Gaussians, (N, 2) for surfels."""
        return torch.exp(self.log_scales)

    def rotations(self) -> Tensor:
        """Normalised quaternions q/|q|, (N, 4), (w, x, y, z)."""
        return F.normalize(self.quats, dim=-1)

    def rotmats(self) -> Tensor:
        """Rotation matrices R(q/|q|), (N, 3, 3); column k is local axis k in world space."""
        return quat_to_rotmat(self.quats)

    # ---- structural operations -------------------------------------------------------
    def _tensor_items(self) -> dict[str, Tensor]:
        out = {}
        for name in self._ROW_FIELDS:
            t = getattr(self, name)
            if t is not None:
                out[name] = t
        return out

    def _map(self, fn) -> Any:
        changes = {name: fn(t) for name, t in self._tensor_items().items()}
        return dataclasses.replace(self, **changes)

    def to(self, *args, **kwargs):
        """Copy (or alias, as ``Tensor.to`` does) every tensor with ``Tensor.to(*args, **kwargs)``."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def detach(self):
        """The same values with every tensor detached from the autograd graph."""
        return self._map(lambda t: t.detach())

    def clone(self):
        """Independent copy of every tensor (autograd history kept, as ``Tensor.clone``)."""
        return self._map(lambda t: t.clone())

    def index(self, idx):
        """Rows selected by a boolean mask (N,), an integer index tensor/list, or a slice."""
        n = len(self)
        if isinstance(idx, slice):
            return self._map(lambda t: t[idx])
        if not isinstance(idx, Tensor):
            idx = torch.as_tensor(idx)
            if idx.numel() == 0:
                idx = idx.to(torch.long)
        idx = idx.to(self.device)
        if idx.dtype == torch.bool:
            if idx.shape != (n,):
                raise SceneError(
                    f"{self._KIND}.index: boolean mask has shape {tuple(idx.shape)}, expected ({n},)"
                )
        elif idx.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8):
            idx = idx.reshape(-1).to(torch.long)
            if idx.numel() and (int(idx.max()) >= n or int(idx.min()) < -n):
                raise SceneError(f"{self._KIND}.index: index out of range for {n} rows")
        else:
            raise SceneError(f"{self._KIND}.index: expected a bool mask or integer indices, got {idx.dtype}")
        return self._map(lambda t: t[idx])

    def _check_compatible(self, other) -> None:
        if type(other) is not type(self):
            raise SceneError(f"{self._KIND}.cat: cannot concatenate {type(other).__name__} to {type(self).__name__}")
        if other.sh.shape[1] != self.sh.shape[1]:
            raise SceneError(
                f"{self._KIND}.cat: sh degree differs ({self.sh_degree} vs {other.sh_degree}); "
                "pad or truncate sh first"
            )
        if other.sb_lobes != self.sb_lobes:
            raise SceneError(f"{self._KIND}.cat: sb lobe count differs ({self.sb_lobes} vs {other.sb_lobes})")
        if other.device != self.device or other.dtype != self.dtype:
            raise SceneError(
                f"{self._KIND}.cat: device/dtype differ ({self.device}/{self.dtype} vs {other.device}/{other.dtype})"
            )

    def cat(self, other):
        """Rows of ``self`` followed by the rows of ``other`` (same SH degree, lobes, device, dtype)."""
        self._check_compatible(other)
        mine, theirs = self._tensor_items(), other._tensor_items()
        changes = {name: torch.cat((t, theirs[name]), dim=0) for name, t in mine.items()}
        return dataclasses.replace(self, **changes)

    def tensors(self) -> dict[str, Tensor]:
        """Optimisable raw tensors by name (``sb`` only when present), for optimiser groups."""
        return {name: t for name, t in self._tensor_items().items() if name in self._OPT_FIELDS}

    @staticmethod
    def _sh_from_dict(d: dict[str, Tensor]) -> Tensor:
        # Trainers that want separate learning rates for DC and rest keep two leaves and
        # hand them back as sh_dc (N,1,3) + sh_rest (N,M,3); the set stores their concatenation.
        if "sh" in d:
            return d["sh"]
        if "sh_dc" in d:
            rest = d.get("sh_rest")
            if rest is None or rest.shape[1] == 0:
                return d["sh_dc"]
            return torch.cat((d["sh_dc"], rest), dim=1)
        raise SceneError("from_tensors: need 'sh' or 'sh_dc' (+ 'sh_rest')")

    # ---- validation ------------------------------------------------------------------
    def _check_shape(self, name: str, t: Tensor | None, trailing: tuple[int, ...], n: int) -> None:
        where = f"{self._KIND}.{name}"
        if not isinstance(t, Tensor):
            raise SceneError(f"{where}: expected a torch.Tensor, got {type(t).__name__}")
        if t.ndim != 1 + len(trailing) or t.shape[0] != n or tuple(t.shape[1:]) != trailing:
            want = "(" + ", ".join(["N"] + [str(s) for s in trailing]) + ")"
            raise SceneError(f"{where}: shape {tuple(t.shape)} does not match {want} with N = {n}")

    def _validate_common(self) -> int:
        if not isinstance(self.means, Tensor) or self.means.ndim != 2 or self.means.shape[1] != 3:
            shape = tuple(self.means.shape) if isinstance(self.means, Tensor) else type(self.means).__name__
            raise SceneError(f"{self._KIND}.means: expected shape (N, 3), got {shape}")
        n = len(self)
        self._check_shape("quats", self.quats, (4,), n)
        self._check_shape("log_scales", self.log_scales, (self._SCALE_DIMS,), n)
        if not isinstance(self.sh, Tensor) or self.sh.ndim != 3 or self.sh.shape[2] != 3:
            raise SceneError(
                f"{self._KIND}.sh: expected shape (N, (D+1)^2, 3), got "
                f"{tuple(self.sh.shape) if isinstance(self.sh, Tensor) else type(self.sh).__name__}"
            )
        try:
            self.sh_degree
        except SceneError as e:
            raise SceneError(f"{self._KIND}.{e}") from None
        self._check_shape("sh", self.sh, (int(self.sh.shape[1]), 3), n)
        if self.sb is not None:
            if not isinstance(self.sb, Tensor) or self.sb.ndim != 3 or self.sb.shape[1] < 1:
                raise SceneError(
                    f"{self._KIND}.sb: expected shape (N, K>=1, 6) or None for SH-only colour"
                )
            self._check_shape("sb", self.sb, (int(self.sb.shape[1]), SB_PARAMS_PER_LOBE), n)
        for name, t in self._tensor_items().items():
            if not t.is_floating_point():
                raise SceneError(f"{self._KIND}.{name}: dtype {t.dtype} is not floating point")
            if t.dtype != self.dtype or t.device != self.device:
                raise SceneError(
                    f"{self._KIND}.{name}: {t.dtype} on {t.device}, but means is {self.dtype} on {self.device}"
                )
            if n and not _all_finite(t):
                raise SceneError(f"{self._KIND}.{name}: non-finite value (NaN or inf) in row {_first_bad_row(t)}")
        if n:
            norms = self.quats.detach().norm(dim=-1)
            if not bool((norms > 0).all()):
                row = int(torch.nonzero(norms <= 0)[0, 0])
                raise SceneError(f"{self._KIND}.quats: zero quaternion in row {row} has no rotation")
        return n


# --------------------------------------------------------------------------------------
# Gaussians
# --------------------------------------------------------------------------------------


@dataclass
class GaussianSet(_PrimitiveSet):
    """M 3D Gaussians (METHOD.md §2.2), raw parameters.

    Activated: position ``means``; rotation ``rotations()`` = q/|q|; scales ``scales()`` =
    exp(log_scales); peak opacity ``opacities()`` = sigmoid(raw) or max(raw, 0).
    """

    means: Tensor
    """(N, 3) centres, world units."""
    quats: Tensor
    """(N, 4) raw quaternions (w, x, y, z), unnormalised."""
    log_scales: Tensor
    """(N, 3) log standard deviations along the local axes."""
    opacity_raw: Tensor
    """(N,) raw peak opacity (a logit when sigmoid, the value itself when linear)."""
    sh: Tensor
    """(N, (D+1)^2, 3) SH coefficients, DC at index 0."""
    sb: Tensor | None = None
    """(N, K, 6) spherical-beta lobes (raw r, g, b, theta, phi, beta~); None = SH colour only."""
    opacity_activation: str = "sigmoid"
    """"sigmoid" (initialisation stages) or "linear" (joint stage: clamp at 0)."""

    _ROW_FIELDS: ClassVar[tuple[str, ...]] = ("means", "quats", "log_scales", "opacity_raw", "sh", "sb")
    _OPT_FIELDS: ClassVar[tuple[str, ...]] = ("means", "quats", "log_scales", "opacity_raw", "sh", "sb")
    _SCALE_DIMS: ClassVar[int] = 3
    _KIND: ClassVar[str] = "gaussians"

    def opacities(self) -> Tensor:
        """(N,) peak opacity sigma: sigmoid(raw) or max(raw, 0) (GES's ReLU), per ``opacity_activation``."""
        if self.opacity_activation == "sigmoid":
            return torch.sigmoid(self.opacity_raw)
        if self.opacity_activation == "linear":
            return self.opacity_raw.clamp_min(0)
        raise SceneError(
            f"gaussians.opacity_activation: {self.opacity_activation!r} is not one of {OPACITY_ACTIVATIONS}"
        )

    def activated(self) -> GaussianParams:
        """The activated tensors every renderer takes (autograd flows back to the raw ones):
        means, raw quats (the kernels normalise), scales exp(log_scales), ``opacities()``, sh, sb."""
        return GaussianParams(means=self.means, quats=self.quats, scales=self.scales(), opacities=self.opacities(),
                              sh=self.sh, sb=self.sb)

    def switch_to_linear_opacity(self) -> "GaussianSet":
        """Switch to the joint-stage linear activation in place (METHOD.md §2.2, GES ``change_opac_act_linear``).

        opacity_raw <- sigmoid(opacity_raw), so ``opacities()`` is unchanged; the new raw tensor is
        a fresh leaf (``requires_grad`` kept), so an optimiser must re-register it. No-op if already
        linear. Returns self.
        """
        if self.opacity_activation == "linear":
            return self
        if self.opacity_activation != "sigmoid":
            self.opacities()  # raises the SceneError naming the bad value
        wants_grad = self.opacity_raw.requires_grad
        with torch.no_grad():
            new = torch.sigmoid(self.opacity_raw.detach())
        self.opacity_raw = new.requires_grad_(wants_grad)
        self.opacity_activation = "linear"
        return self

    def _check_compatible(self, other) -> None:
        super()._check_compatible(other)
        if other.opacity_activation != self.opacity_activation:
            raise SceneError(
                f"gaussians.cat: opacity activations differ ({self.opacity_activation} vs {other.opacity_activation})"
            )

    def validate(self) -> "GaussianSet":
        """Check shapes, dtypes, devices, finiteness; raise SceneError naming the field. Returns self."""
        n = self._validate_common()
        if self.opacity_activation not in OPACITY_ACTIVATIONS:
            raise SceneError(
                f"gaussians.opacity_activation: {self.opacity_activation!r} is not one of {OPACITY_ACTIVATIONS}"
            )
        self._check_shape("opacity_raw", self.opacity_raw, (), n)
        return self

    @classmethod
    def from_tensors(cls, d: dict[str, Tensor], *, opacity_activation: str = "sigmoid") -> "GaussianSet":
        """Inverse of :meth:`tensors`; accepts ``sh`` or ``sh_dc`` + ``sh_rest``."""
        missing = [k for k in ("means", "quats", "log_scales", "opacity_raw") if k not in d]
        if missing:
            raise SceneError(f"gaussians.from_tensors: missing {missing}")
        return cls(
            means=d["means"],
            quats=d["quats"],
            log_scales=d["log_scales"],
            opacity_raw=d["opacity_raw"],
            sh=cls._sh_from_dict(d),
            sb=d.get("sb"),
            opacity_activation=opacity_activation,
        )

    @classmethod
    def empty(
        cls,
        n: int = 0,
        sh_degree: int = 3,
        sb_lobes: int = 0,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        opacity_activation: str = "sigmoid",
    ) -> "GaussianSet":
        """n Gaussians with neutral values: origin, identity rotation, unit scale, raw opacity 0, black-grey SH 0."""
        kw = dict(dtype=dtype, device=device)
        quats = torch.zeros(n, 4, **kw)
        quats[:, 0] = 1
        return cls(
            means=torch.zeros(n, 3, **kw),
            quats=quats,
            log_scales=torch.zeros(n, 3, **kw),
            opacity_raw=torch.zeros(n, **kw),
            sh=torch.zeros(n, num_sh_coeffs(sh_degree), 3, **kw),
            sb=torch.zeros(n, sb_lobes, SB_PARAMS_PER_LOBE, **kw) if sb_lobes > 0 else None,
            opacity_activation=opacity_activation,
        )


# --------------------------------------------------------------------------------------
# Surfels
# --------------------------------------------------------------------------------------


@dataclass
class SurfelSet(_PrimitiveSet):
    """N surfels: oriented 2D discs (METHOD.md §2.1), raw parameters.

    Local frame R = R(q/|q|); tangent axes t_u = s_u R[:,0], t_v = s_v R[:,1]; normal R[:,2].
    Alpha is min(1, w G(u, v)) with a shared constant w, so there is no opacity parameter.
    """

    means: Tensor
    """(N, 3) centres, world units."""
    quats: Tensor
    """(N, 4) raw quaternions (w, x, y, z), unnormalised."""
    log_scales: Tensor
    """(N, 2) log scales (s_u, s_v) of the two tangent axes."""
    sh: Tensor
    """(N, (D+1)^2, 3) SH coefficients, DC at index 0."""
    sb: Tensor | None = None
    """(N, K, 6) spherical-beta lobes; None = SH colour only."""
    eps: Tensor | None = None
    """(N,) depth margin epsilon in view-depth units, >= 0, not optimised; None means zeros (not computed yet)."""

    _ROW_FIELDS: ClassVar[tuple[str, ...]] = ("means", "quats", "log_scales", "sh", "sb", "eps")
    _OPT_FIELDS: ClassVar[tuple[str, ...]] = ("means", "quats", "log_scales", "sh", "sb")
    _SCALE_DIMS: ClassVar[int] = 2
    _KIND: ClassVar[str] = "surfels"

    def __post_init__(self) -> None:
        if self.eps is None and isinstance(self.means, Tensor) and self.means.ndim >= 1:
            self.eps = torch.zeros(self.means.shape[0], dtype=self.means.dtype, device=self.means.device)

    def activated(self) -> SurfelParams:
        """The activated tensors every renderer takes (autograd flows back to the raw ones):
        means, raw quats, scales exp(log_scales), sh, sb, eps."""
        return SurfelParams(means=self.means, quats=self.quats, scales=self.scales(), sh=self.sh, eps=self.eps,
                            sb=self.sb)

    def normals(self) -> Tensor:
        """(N, 3) unit normals n = R[:, 2] (not flipped towards any camera)."""
        return self.rotmats()[..., :, 2]

    def tangent_axes(self) -> tuple[Tensor, Tensor]:
        """Scaled tangent axes (t_u, t_v) = (s_u R[:,0], s_v R[:,1]), each (N, 3)."""
        r = self.rotmats()
        s = self.scales()
        return r[..., :, 0] * s[:, 0:1], r[..., :, 1] * s[:, 1:2]

    def validate(self) -> "SurfelSet":
        """Check shapes, dtypes, devices, finiteness and eps >= 0; raise SceneError naming the field."""
        n = self._validate_common()
        self._check_shape("eps", self.eps, (), n)
        if n and not bool((self.eps >= 0).all()):
            row = int(torch.nonzero(self.eps < 0)[0, 0])
            raise SceneError(f"surfels.eps: negative depth margin {float(self.eps[row])} in row {row}")
        return self

    @classmethod
    def from_tensors(cls, d: dict[str, Tensor], *, eps: Tensor | None = None) -> "SurfelSet":
        """Inverse of :meth:`tensors`; ``eps`` from the keyword or ``d["eps"]`` (zeros if neither)."""
        missing = [k for k in ("means", "quats", "log_scales") if k not in d]
        if missing:
            raise SceneError(f"surfels.from_tensors: missing {missing}")
        return cls(
            means=d["means"],
            quats=d["quats"],
            log_scales=d["log_scales"],
            sh=cls._sh_from_dict(d),
            sb=d.get("sb"),
            eps=eps if eps is not None else d.get("eps"),
        )

    @classmethod
    def empty(
        cls,
        n: int = 0,
        sh_degree: int = 3,
        sb_lobes: int = 0,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> "SurfelSet":
        """n surfels with neutral values: origin, identity rotation, unit scales, SH 0, eps 0."""
        kw = dict(dtype=dtype, device=device)
        quats = torch.zeros(n, 4, **kw)
        quats[:, 0] = 1
        return cls(
            means=torch.zeros(n, 3, **kw),
            quats=quats,
            log_scales=torch.zeros(n, 2, **kw),
            sh=torch.zeros(n, num_sh_coeffs(sh_degree), 3, **kw),
            sb=torch.zeros(n, sb_lobes, SB_PARAMS_PER_LOBE, **kw) if sb_lobes > 0 else None,
            eps=torch.zeros(n, **kw),
        )


# --------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------

# Float columns of one PLY row in the GES layout: x y z, f_dc 3, f_rest 45, opacity, scale 3, rot 4.
_GES_FLOATS_PER_ROW = 3 + 3 + 45 + 1 + 3 + 4


@dataclass
class Model:
    """A DP-GES scene: Gaussians (fine detail) plus surfels (coarse geometry and appearance)."""

    gaussians: GaussianSet = field(default_factory=GaussianSet.empty)
    """The 3D Gaussians."""
    surfels: SurfelSet = field(default_factory=SurfelSet.empty)
    """The surfels."""
    settings: Optional["RenderSettings"] = None
    """How the model renders (layers, w, near, background, ...; :mod:`dpges.scene.settings`);
    None = not recorded (a file from an older dpges: the run's config.json or the defaults)."""

    @property
    def num_gaussians(self) -> int:
        return len(self.gaussians)

    @property
    def num_surfels(self) -> int:
        return len(self.surfels)

    @property
    def num_primitives(self) -> int:
        """Gaussians + surfels (the count the paper's storage and budgets refer to)."""
        return len(self.gaussians) + len(self.surfels)

    def row_nbytes(self, *, kind_flag: bool = True) -> int:
        """Bytes per row of ``model.ply``: 59 floats of the GES layout, 6K floats of SB lobes
        (K = the larger lobe count of the two sets), 1 byte for ``kind``."""
        k = max(self.gaussians.sb_lobes, self.surfels.sb_lobes)
        return 4 * (_GES_FLOATS_PER_ROW + SB_PARAMS_PER_LOBE * k) + (1 if kind_flag else 0)

    def storage_bytes(self, *, kind_flag: bool = True) -> int:
        """Size of the data section of ``save_ply``'s file (the header adds about 1-2 kB)."""
        return self.num_primitives * self.row_nbytes(kind_flag=kind_flag)

    def validate(self) -> "Model":
        """Validate both sets (SceneError names the set and field). Returns self."""
        if not isinstance(self.gaussians, GaussianSet):
            raise SceneError(f"model.gaussians: expected GaussianSet, got {type(self.gaussians).__name__}")
        if not isinstance(self.surfels, SurfelSet):
            raise SceneError(f"model.surfels: expected SurfelSet, got {type(self.surfels).__name__}")
        self.gaussians.validate()
        self.surfels.validate()
        return self

    def to(self, *args, **kwargs) -> "Model":
        return Model(self.gaussians.to(*args, **kwargs), self.surfels.to(*args, **kwargs), self.settings)

    def detach(self) -> "Model":
        return Model(self.gaussians.detach(), self.surfels.detach(), self.settings)

    def clone(self) -> "Model":
        return Model(self.gaussians.clone(), self.surfels.clone(), self.settings)
