"""``model.ply``: read and write DP-GES models in the GES file layout (METHOD.md §2.4).

Layout written by :func:`save_ply` (one ``vertex`` element, binary little-endian, one row per
primitive, Gaussians first, then surfels):

=====================  ===========================================================================
property               meaning
=====================  ===========================================================================
x y z                  position
f_dc_0..2              SH DC coefficient of r, g, b
f_rest_0..44           SH rest, channel-major: f_rest_{c*15+j} = coefficient j+1 of channel c;
                       zero-padded above the set's SH degree (GES's viewer reads all 45)
opacity                Gaussians: linear peak opacity (sigmoid(raw) for a sigmoid set, raw
                       for a linear one); surfels: 1000 + eps (GES's "mod_depth" convention)
scale_0..2             log scales; surfels carry GES's pad scale_2 = log(0.1 mean(s_u, s_v)),
                       the value GES itself writes after its joint start (a thin disc for any
                       3D reader); dpges ignores it for surfels on load
rot_0..3               raw quaternion (w, x, y, z)
sb_params_0..6K-1      (added, only when a set uses SB) DBS layout: sb_params_{p*K+k} =
                       parameter p in (r, g, b, theta, phi, beta~) of lobe k
kind                   (added, uchar, optional) 0 = Gaussian, 1 = surfel
=====================  ===========================================================================

``comment dpges ...`` header lines record the dpges version and, per set, the row count,
the true SH degree and lobe count, so the zero padding is trimmed on load, and the model's
render settings (``comment dpges render ...``: layers, w, near, cutoff, mip filter, frustum
clamp, background; :mod:`dpges.scene.settings`), so the file renders as trained on its own.
A file with surfels and no ``dpges`` comment at all (GES's own output) loads with GES's
settings (one layer, w = 255). GES's viewer
skips comment lines and ignores unknown properties, so dpges files open there unchanged.

Precision: surfel eps is stored as float32(1000 + eps), so it comes back rounded to the
float32 spacing near 1000 (2^-14 ~ 6.1e-5 below 1024, 2^-13 above); every other value is
stored bit-exactly. A sigmoid Gaussian set comes back as a linear one with the same opacities.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path

import numpy as np
import plyfile

from dpges.atomic import atomic_open
import torch

from .settings import COMMENT_PREFIX, RenderSettings
from .params import (
    MAX_SH_DEGREE,
    SB_PARAMS_PER_LOBE,
    GaussianSet,
    Model,
    SceneError,
    SurfelSet,
    num_sh_coeffs,
)

__all__ = ["save_ply", "load_ply", "SURFEL_OPACITY_OFFSET", "SURFEL_SCALE2_PAD"]

SURFEL_OPACITY_OFFSET = 1000.0
"""Surfel rows store opacity = 1000 + eps; GES's viewer splits the sets at the first row > 1000."""

SURFEL_SCALE2_PAD = 0.1
"""Surfel scale_2 = log(0.1 * mean(s_u, s_v)), GES's ``change_scale2D_2_3D`` padding."""

_REST_PER_CHANNEL = num_sh_coeffs(MAX_SH_DEGREE) - 1  # 15
_SB_NAMES = ("r", "g", "b", "theta", "phi", "beta")
_COMMENT_SET = re.compile(r"^dpges (gaussians|surfels) (\d+) sh_degree (\d+) sb_lobes (\d+)\b")
_REQUIRED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
             "rot_0", "rot_1", "rot_2", "rot_3")


def _dpges_version() -> str:
    try:
        from importlib.metadata import version

        return version("dpges")
    except Exception:
        pass
    try:
        import dpges

        return str(getattr(dpges, "__version__", "unknown"))
    except Exception:
        return "unknown"


# --------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------


def _np32(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float32).numpy()


def _rest_block(sh: torch.Tensor) -> np.ndarray:
    """(N, 45) channel-major f_rest: column c*15 + j holds sh[:, j+1, c], zero beyond the degree."""
    n, m = sh.shape[0], sh.shape[1] - 1
    out = np.zeros((n, 3, _REST_PER_CHANNEL), dtype=np.float32)
    if m:
        out[:, :, :m] = _np32(sh[:, 1:, :]).transpose(0, 2, 1)
    return out.reshape(n, 3 * _REST_PER_CHANNEL)


def _sb_block(sb: torch.Tensor | None, n: int, k_file: int) -> np.ndarray:
    """(N, 6 K_file) DBS-ordered lobes: column p*K_file + k holds sb[:, k, p]; missing lobes are 0."""
    out = np.zeros((n, SB_PARAMS_PER_LOBE, k_file), dtype=np.float32)
    if sb is not None and sb.shape[1]:
        out[:, :, : sb.shape[1]] = _np32(sb).transpose(0, 2, 1)
    return out.reshape(n, SB_PARAMS_PER_LOBE * k_file)


def _set_columns(prims, opacity: np.ndarray, scales3: np.ndarray, k_file: int) -> np.ndarray:
    """One (N, 59 + 6K) float32 block in file column order."""
    n = len(prims)
    parts = [
        _np32(prims.means),
        _np32(prims.sh[:, 0, :]),
        _rest_block(prims.sh),
        opacity.reshape(n, 1),
        scales3,
        _np32(prims.quats),
    ]
    if k_file:
        parts.append(_sb_block(prims.sb, n, k_file))
    return np.concatenate(parts, axis=1).astype(np.float32, copy=False)


def _property_names(k_file: int) -> list[str]:
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * _REST_PER_CHANNEL)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    names += [f"sb_params_{i}" for i in range(SB_PARAMS_PER_LOBE * k_file)]
    return names


def save_ply(path: str | os.PathLike, model: Model, *, gaussian_kind_flag: bool = True) -> Path:
    """Write ``model`` to ``path`` in the GES layout (module docstring), atomically.

    gaussian_kind_flag: add the ``kind`` uchar column (0 Gaussian, 1 surfel). Without it the
    file has exactly the property list GES writes (plus ``sb_params_*`` when SB is used) and
    readers tell the sets apart by opacity >= 1000 only.

    All values are written as float32 (a float64 model is rounded once, on write).

    Raises SceneError if the model is invalid, or, without the kind column, if a Gaussian's
    stored opacity is >= 1000 (it would read back as a surfel). Warns when a surfel row's
    stored opacity is exactly 1000 (eps rounds to 0), which GES's viewer (test: > 1000)
    would take for a Gaussian. Returns the path written.
    """
    path = Path(path)
    try:
        model.validate()
    except SceneError as e:
        raise SceneError(f"{path}: refusing to write an invalid model: {e}") from None
    g, s = model.gaussians, model.surfels
    k_file = max(g.sb_lobes, s.sb_lobes)

    with torch.no_grad():
        g_opac = _np32(g.opacities() if g.opacity_activation == "sigmoid" else g.opacity_raw)
        # Compute 1000 + eps in float64 so the float32 value is the correctly rounded one.
        s_opac = (s.eps.detach().to("cpu", torch.float64).numpy() + SURFEL_OPACITY_OFFSET).astype(np.float32)
        ls = s.log_scales.detach().to(torch.float32)
        # log(0.1 * (e^a + e^b) / 2), without overflow for large log scales.
        pad = torch.logaddexp(ls[:, 0], ls[:, 1]) + math.log(SURFEL_SCALE2_PAD / 2.0)
        s_scales = torch.cat((ls, pad[:, None]), dim=1).cpu().numpy()
    g_scales = _np32(g.log_scales)

    if len(g) and (g_opac >= SURFEL_OPACITY_OFFSET).any():
        row = int(np.nonzero(g_opac >= SURFEL_OPACITY_OFFSET)[0][0])
        msg = (f"{path}: Gaussian row {row} has opacity {float(g_opac[row])} >= 1000, which the GES "
               "layout reserves for surfels")
        if not gaussian_kind_flag:
            raise SceneError(msg + "; clamp the opacities or save with gaussian_kind_flag=True")
        warnings.warn(msg + "; only readers of the 'kind' column will classify it correctly", stacklevel=2)
    if len(s) and (s_opac <= SURFEL_OPACITY_OFFSET).any():
        warnings.warn(
            f"{path}: {int((s_opac <= SURFEL_OPACITY_OFFSET).sum())} surfel(s) have eps ~ 0 (stored "
            "opacity == 1000); GES's viewer would read them as Gaussians", stacklevel=2)

    names = _property_names(k_file)
    block = np.concatenate(
        (_set_columns(g, g_opac, g_scales, k_file), _set_columns(s, s_opac, s_scales, k_file)), axis=0
    )
    dtype = np.dtype([(name, "<f4") for name in names] + ([("kind", "u1")] if gaussian_kind_flag else []))
    # Assemble the packed rows as bytes (float block, then the kind byte) and view them as the
    # record type: ~10x faster than assigning 60-70 strided fields one by one.
    n_float_bytes = 4 * len(names)
    buf = np.empty((block.shape[0], dtype.itemsize), dtype=np.uint8)
    buf[:, :n_float_bytes] = np.ascontiguousarray(block, dtype="<f4").view(np.uint8).reshape(-1, n_float_bytes)
    if gaussian_kind_flag:
        buf[: len(g), n_float_bytes] = 0
        buf[len(g):, n_float_bytes] = 1
    rows = buf.view(dtype).reshape(-1)

    comments = [
        f"dpges {_dpges_version()} model (GES layout: Gaussians first, surfels last, "
        f"surfel opacity = 1000 + depth margin)",
        f"dpges gaussians {len(g)} sh_degree {g.sh_degree} sb_lobes {g.sb_lobes} opacity linear",
        f"dpges surfels {len(s)} sh_degree {s.sh_degree} sb_lobes {s.sb_lobes} scale_2 ges_pad_0.1",
    ]
    if model.settings is not None:
        comments.append(model.settings.validate(str(path)).to_comment())
    ply = plyfile.PlyData([plyfile.PlyElement.describe(rows, "vertex")], text=False, byte_order="<",
                          comments=comments)
    with atomic_open(path) as f:
        ply.write(f)
    return path


# --------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------


def _indexed(names: list[str], prefix: str, path: Path) -> int:
    """Count of ``prefix<i>`` properties; SceneError unless they are exactly 0..n-1."""
    idx = []
    for name in names:
        if name.startswith(prefix):
            tail = name[len(prefix):]
            if not tail.isdigit():
                raise SceneError(f"{path}: unexpected property {name!r}")
            idx.append(int(tail))
    if sorted(idx) != list(range(len(idx))):
        missing = sorted(set(range(max(idx) + 1)) - set(idx)) if idx else []
        raise SceneError(f"{path}: properties {prefix}* are not numbered 0..{len(idx) - 1} "
                         f"(missing {[prefix + str(i) for i in missing][:5]})")
    return len(idx)


def _parse_comments(comments: list[str], path: Path) -> dict[str, tuple[int, int, int]] | None:
    """{'gaussians': (rows, sh_degree, sb_lobes), 'surfels': (...)} from dpges comments, or None."""
    if not any(c.startswith("dpges ") for c in comments):
        return None
    info = {}
    for c in comments:
        m = _COMMENT_SET.match(c)
        if m:
            info[m.group(1)] = (int(m.group(2)), int(m.group(3)), int(m.group(4)))
    if set(info) != {"gaussians", "surfels"}:
        raise SceneError(f"{path}: dpges header comments are incomplete (found {sorted(info)}); "
                         "the file was edited or truncated in its header")
    return info


def _column(data: np.ndarray, name: str, rows: np.ndarray) -> np.ndarray:
    return np.asarray(data[name][rows], dtype=np.float32)


def _stack(data: np.ndarray, names: list[str], rows: np.ndarray) -> np.ndarray:
    n = int(rows.sum())
    if not names or n == 0:  # an empty set needs no columns (a surfel-only file may lack scale_2)
        return np.zeros((n, len(names)), dtype=np.float32)
    return np.stack([_column(data, nm, rows) for nm in names], axis=1)


def _check_finite(block: np.ndarray, names: list[str], what: str, path: Path) -> None:
    # NaN/inf always make a float64 sum non-finite, and the sum is much cheaper than isfinite().
    if block.size and not np.isfinite(block.sum(dtype=np.float64)):
        bad_r, bad_c = np.argwhere(~np.isfinite(block))[0]
        raise SceneError(f"{path}: non-finite value ({block[bad_r, bad_c]}) in property "
                         f"{names[bad_c]!r} of {what} row {bad_r}")


def _read_set(data, rows, *, n_rest_file: int, k_file: int, sh_degree: int, sb_lobes: int,
              n_scales: int, what: str, path: Path):
    """Common columns of one set -> dict of float32 tensors (means, quats, log_scales, sh, sb)."""
    n = int(rows.sum())
    m_file = n_rest_file // 3
    m = num_sh_coeffs(sh_degree) - 1
    xyz_names = ["x", "y", "z"]
    dc_names = ["f_dc_0", "f_dc_1", "f_dc_2"]
    rest_names = [f"f_rest_{i}" for i in range(n_rest_file)]
    scale_names = [f"scale_{i}" for i in range(n_scales)]
    rot_names = ["rot_0", "rot_1", "rot_2", "rot_3"]
    sb_names = [f"sb_params_{i}" for i in range(SB_PARAMS_PER_LOBE * k_file)]

    blocks = {}
    for key, names in (("means", xyz_names), ("dc", dc_names), ("rest", rest_names),
                       ("log_scales", scale_names), ("quats", rot_names), ("sb", sb_names)):
        blocks[key] = _stack(data, names, rows)
        _check_finite(blocks[key], names, what, path)

    rest = blocks["rest"].reshape(n, 3, m_file).transpose(0, 2, 1)  # (N, M_file, 3)
    if m < m_file and rest[:, m:, :].any():
        raise SceneError(f"{path}: header says {what} have SH degree {sh_degree}, but f_rest "
                         "coefficients above it are non-zero")
    sh = np.concatenate((blocks["dc"][:, None, :], rest[:, :m, :]), axis=1)
    out = {
        "means": blocks["means"],
        "quats": blocks["quats"],
        "log_scales": blocks["log_scales"],
        "sh": sh,
    }
    if sb_lobes:
        sb = blocks["sb"].reshape(n, SB_PARAMS_PER_LOBE, k_file).transpose(0, 2, 1)  # (N, K_file, 6)
        if sb_lobes < k_file and sb[:, sb_lobes:, :].any():
            raise SceneError(f"{path}: header says {what} have {sb_lobes} SB lobes, but sb_params "
                             "of the higher lobes are non-zero")
        out["sb"] = sb[:, :sb_lobes, :]
    return {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in out.items()}


def load_ply_skipping_nonfinite(path: str | os.PathLike, *, opacity: str = "auto") -> tuple[Model, int]:
    """:func:`load_ply` for viewers: rows holding a NaN or inf are dropped instead of refused.

    Returns (model, number of rows dropped); every other problem raises as in :func:`load_ply`.
    """
    return _load_ply(path, opacity=opacity, skip_nonfinite=True)


def load_ply(path: str | os.PathLike, *, opacity: str = "auto") -> Model:
    """Read a dpges, GES or plain 3DGS ``.ply`` into a :class:`Model` (float32, CPU).

    Sets: the ``kind`` column when present; otherwise rows with opacity >= 1000 are surfels
    (eps = opacity - 1000) and the rest Gaussians, whatever the row order.

    SH degree: from the number of ``f_rest`` properties (0, 9, 24, 45 -> 0..3, read as
    channel-major ``f_rest_{c*M+j}``); a dpges header comment gives each set's true degree and
    lobe count, and the zero padding above it is dropped.

    opacity: how Gaussian ``opacity`` values are interpreted.
      * ``"linear"``: the stored value is the (GES joint-stage) linear opacity; the set gets
        ``opacity_activation="linear"`` and ``opacity_raw`` = the stored value.
      * ``"sigmoid"``: the stored value is a 3DGS logit; ``opacity_activation="sigmoid"``.
      * ``"auto"``: linear for dpges files (header comment) and GES files; sigmoid when the file
        has the ``nx ny nz`` properties that 3DGS-family writers (3DGS, 2DGS, DBS, gsplat)
        emit and GES does not, and no surfel rows. Values alone cannot tell the conventions
        apart, so pass the mode explicitly when you know the producer.

    Raises SceneError (naming the file and the problem) for missing or unreadable files,
    corrupt or truncated data, a missing ``vertex`` element or property, inconsistent
    numbering, NaN/inf values, or header comments that contradict the data.
    """
    return _load_ply(path, opacity=opacity, skip_nonfinite=False)[0]


def _load_ply(path, *, opacity: str, skip_nonfinite: bool) -> tuple[Model, int]:
    path = Path(path)
    if opacity not in ("auto", "linear", "sigmoid"):
        raise SceneError(f"load_ply: opacity must be 'auto', 'linear' or 'sigmoid', not {opacity!r}")
    if not path.is_file():
        raise SceneError(f"{path}: no such file (expected a model .ply written by dpges, GES or 3DGS)")
    try:
        # A memory map is ~1000x faster than plyfile's stream reader for binary files; every
        # column is copied out below, so nothing keeps the map alive after we return.
        ply = plyfile.PlyData.read(str(path), mmap="r")
    except plyfile.PlyParseError as e:
        raise SceneError(f"{path}: not a readable PLY file ({e}); the file is corrupt or truncated, "
                         "re-export it") from None
    except (OSError, ValueError, EOFError, UnicodeDecodeError, MemoryError) as e:
        raise SceneError(f"{path}: cannot read PLY ({type(e).__name__}: {e})") from None

    element_names = [el.name for el in ply.elements]
    if "vertex" not in element_names:
        raise SceneError(f"{path}: no 'vertex' element (found {element_names}); a splat PLY has one "
                         "'vertex' element with a row per primitive")
    vertex = ply["vertex"]
    data = vertex.data
    names = [p.name for p in vertex.properties]
    for p in vertex.properties:
        if not isinstance(p, plyfile.PlyProperty) or isinstance(p, plyfile.PlyListProperty):
            raise SceneError(f"{path}: property {p.name!r} is a list; splat PLY properties are scalars")

    missing = [nm for nm in _REQUIRED if nm not in names]
    if missing:
        raise SceneError(f"{path}: vertex element lacks propert{'y' if len(missing) == 1 else 'ies'} "
                         f"{missing}; expected the GES/3DGS layout (x y z f_dc_0..2 f_rest_* opacity "
                         "scale_0..2 rot_0..3)")
    n_rest_file = _indexed(names, "f_rest_", path)
    if n_rest_file not in {3 * (num_sh_coeffs(d) - 1) for d in range(MAX_SH_DEGREE + 1)}:
        raise SceneError(f"{path}: {n_rest_file} f_rest properties; expected 0, 9, 24 or 45 "
                         "(SH degree 0..3)")
    file_degree = next(d for d in range(MAX_SH_DEGREE + 1) if 3 * (num_sh_coeffs(d) - 1) == n_rest_file)
    n_sb = _indexed(names, "sb_params_", path)
    if n_sb % SB_PARAMS_PER_LOBE:
        raise SceneError(f"{path}: {n_sb} sb_params properties is not a multiple of 6 "
                         f"({', '.join(_SB_NAMES)} per lobe)")
    k_file = n_sb // SB_PARAMS_PER_LOBE
    info = _parse_comments(list(ply.comments), path)

    # Which rows are surfels.
    opac = np.asarray(data["opacity"], dtype=np.float32)
    finite_rows = np.ones(len(opac), dtype=bool)
    if skip_nonfinite:
        for nm in names:
            if nm != "kind":
                finite_rows &= np.isfinite(np.asarray(data[nm], dtype=np.float32))
        opac = np.where(finite_rows, opac, 0.0).astype(np.float32)
    if not np.isfinite(opac).all():
        row = int(np.nonzero(~np.isfinite(opac))[0][0])
        raise SceneError(f"{path}: non-finite value ({opac[row]}) in property 'opacity' of row {row}")
    if "kind" in names:
        kind = np.asarray(data["kind"])
        bad = ~np.isin(kind, (0, 1))
        if bad.any():
            row = int(np.nonzero(bad)[0][0])
            raise SceneError(f"{path}: 'kind' must be 0 (Gaussian) or 1 (surfel), row {row} has {kind[row]}")
        is_surfel = kind == 1
    else:
        # GES's viewer tests > 1000; >= also keeps a surfel whose eps rounded to 0.
        is_surfel = opac >= SURFEL_OPACITY_OFFSET
    is_gauss = ~is_surfel
    n_g, n_s = int(is_gauss.sum()), int(is_surfel.sum())
    n_skipped = int((~finite_rows).sum())

    if info is not None:
        counts, want = (n_g, n_s), (info["gaussians"][0], info["surfels"][0])
        if n_skipped:  # a NaN opacity hides a row's set: only the total can be checked
            counts, want = sum(counts), sum(want)
        if counts != want:
            raise SceneError(f"{path}: header comments say {info['gaussians'][0]} Gaussians and "
                             f"{info['surfels'][0]} surfels, the data has {n_g} and {n_s}")
        for what, (_, deg, lobes) in info.items():
            if deg > file_degree:
                raise SceneError(f"{path}: header says {what} have SH degree {deg}, but the file "
                                 f"holds only {n_rest_file} f_rest values")
            if lobes > k_file:
                raise SceneError(f"{path}: header says {what} have {lobes} SB lobes, but the file "
                                 f"holds only {n_sb} sb_params values")
        g_deg, g_lobes = info["gaussians"][1:]
        s_deg, s_lobes = info["surfels"][1:]
    else:
        g_deg = s_deg = file_degree
        g_lobes = s_lobes = k_file
    if n_skipped:
        is_gauss &= finite_rows
        is_surfel &= finite_rows
        n_g, n_s = int(is_gauss.sum()), int(is_surfel.sum())

    if opacity == "auto":
        three_dgs_like = all(nm in names for nm in ("nx", "ny", "nz")) and n_s == 0
        mode = "sigmoid" if (info is None and three_dgs_like) else "linear"
    else:
        mode = opacity

    if n_g and "scale_2" not in names:
        raise SceneError(f"{path}: vertex element lacks property 'scale_2', which 3D Gaussians need "
                         "(a 2DGS surfel-only file has 2 scales; it is not a GES/3DGS model)")

    gd = _read_set(data, is_gauss, n_rest_file=n_rest_file, k_file=k_file, sh_degree=g_deg,
                   sb_lobes=g_lobes, n_scales=3, what="Gaussian", path=path)
    sd = _read_set(data, is_surfel, n_rest_file=n_rest_file, k_file=k_file, sh_degree=s_deg,
                   sb_lobes=s_lobes, n_scales=2, what="surfel", path=path)
    gd["opacity_raw"] = torch.from_numpy(np.ascontiguousarray(opac[is_gauss]))
    # Exact in float32: the difference of two floats in [1000, 2048) is representable.
    eps = torch.from_numpy((opac[is_surfel].astype(np.float64) - SURFEL_OPACITY_OFFSET).astype(np.float32))
    if n_s and (eps < 0).any():
        row = int(torch.nonzero(eps < 0)[0, 0])
        raise SceneError(f"{path}: surfel row {row} (kind 1) has opacity {float(opac[is_surfel][row])} "
                         "< 1000, so its depth margin would be negative")

    render_lines = [c for c in ply.comments if c.startswith(COMMENT_PREFIX + " ") or c == COMMENT_PREFIX]
    if render_lines:
        settings = RenderSettings.from_comment(render_lines[-1], str(path))
    elif info is None and n_s:
        settings = RenderSettings.ges()  # GES's own file: its renderer's one opaque layer
    else:
        settings = None
    model = Model(
        gaussians=GaussianSet.from_tensors(gd, opacity_activation=mode),
        surfels=SurfelSet.from_tensors(sd, eps=eps),
        settings=settings,
    )
    try:
        model.validate()
    except SceneError as e:
        raise SceneError(f"{path}: {e}") from None
    return model, n_skipped
