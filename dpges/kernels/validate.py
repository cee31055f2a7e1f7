"""Input checks shared by the reference and the compiled kernels.

Every public op validates its arguments here before dispatching, so a bad call fails with a
:class:`KernelInputError` that names the argument and says what was expected, instead of a
traceback from deep inside the kernel (or, worse, silently wrong pixels from a NaN).

The checks are deliberately cheap (shape/dtype/device comparisons and one ``isfinite`` pass per
tensor); they run on every call.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

FLOAT_DTYPES = (torch.float32, torch.float64)


class KernelInputError(ValueError):
    """A kernel argument has the wrong shape, dtype, device, or holds NaN/inf."""


def _fmt_shape(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


def check_tensor(
    name: str,
    t: object,
    shape: Sequence[int | None],
    *,
    dtype: torch.dtype | None = None,
    floating: bool = True,
    finite: bool = True,
    allow_pos_inf: bool = False,
) -> Tensor:
    """Check one tensor argument.

    Args:
        name: argument name used in the error message.
        t: the value to check.
        shape: expected shape; ``None`` entries match any size.
        dtype: exact dtype required (overrides ``floating``).
        floating: require float32 or float64.
        finite: reject NaN and +-inf.
        allow_pos_inf: with ``finite``, still accept +inf (used for "no layer" depths).
    Returns:
        ``t`` unchanged.
    Raises:
        KernelInputError: naming ``name``.
    """
    if not isinstance(t, Tensor):
        raise KernelInputError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        raise KernelInputError(f"{name} must have shape {_fmt_shape(shape)}, got {tuple(t.shape)}")
    if dtype is not None:
        if t.dtype != dtype:
            raise KernelInputError(f"{name} must have dtype {dtype}, got {t.dtype}")
    elif floating and t.dtype not in FLOAT_DTYPES:
        raise KernelInputError(f"{name} must be float32 or float64, got {t.dtype}")
    if finite and t.is_floating_point() and t.numel() > 0:
        # Fast path: NaN/inf make the sum non-finite, so a finite sum proves the tensor clean
        # (a full isfinite pass cost ~5 ms per training step); otherwise look properly.
        if bool(torch.isfinite(t.detach().sum())):
            return t
        if allow_pos_inf:
            bad = torch.isnan(t) | (t == float("-inf"))
            what = "NaN or -inf"
        else:
            bad = ~torch.isfinite(t)
            what = "NaN or inf"
        if bool(bad.any()):
            n = int(bad.sum())
            raise KernelInputError(f"{name} contains {n} {what} value(s); fix the upstream computation")
    return t


def check_same(names_tensors: Sequence[tuple[str, Tensor]], *, dtype: bool = True) -> None:
    """All tensors share one device (and, with ``dtype``, one floating dtype)."""
    if not names_tensors:
        return
    n0, t0 = names_tensors[0]
    for n, t in names_tensors[1:]:
        if t.device != t0.device:
            raise KernelInputError(f"{n} is on {t.device} but {n0} is on {t0.device}; put all inputs on one device")
        if dtype and t.dtype != t0.dtype:
            raise KernelInputError(f"{n} has dtype {t.dtype} but {n0} has {t0.dtype}; use one floating dtype")


def check_count(name: str, t: Tensor, n: int, what: str) -> None:
    """``t.shape[0] == n`` (one entry per primitive)."""
    if t.shape[0] != n:
        raise KernelInputError(f"{name} has {t.shape[0]} rows but there are {n} {what}")


def check_image_size(width: object, height: object) -> tuple[int, int]:
    """Positive integer image size."""
    for nm, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise KernelInputError(f"{nm} must be a positive int, got {v!r}")
    return int(width), int(height)  # type: ignore[arg-type]


def check_camera(viewmat: object, K: object, width: object, height: object) -> tuple[int, int]:
    """viewmat (4,4) world->camera, K (3,3) intrinsics with fx, fy > 0, finite; image size."""
    check_tensor("viewmat", viewmat, (4, 4))
    check_tensor("K", K, (3, 3))
    assert isinstance(K, Tensor)
    if not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0):
        raise KernelInputError(f"K must have fx, fy > 0, got fx={float(K[0, 0])}, fy={float(K[1, 1])}")
    return check_image_size(width, height)


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """A finite positive (or non-negative) scalar option."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise KernelInputError(f"{name} must be a number, got {value!r}") from None
    if not (v == v and abs(v) != float("inf")) or v < 0 or (v == 0 and not allow_zero):
        raise KernelInputError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")
    return v


def check_num_layers(num_layers: object) -> int:
    """1 <= num_layers <= 4 (the layer ablation uses 2..4; 1 gives the GES reduction)."""
    if isinstance(num_layers, bool) or not isinstance(num_layers, int) or not 1 <= num_layers <= 4:
        raise KernelInputError(f"num_layers must be an int in 1..4, got {num_layers!r}")
    return num_layers
