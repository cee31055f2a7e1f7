"""The web format ``model.dpweb``: the GPU rows of :mod:`dpges.scene.pack`, quantised, surfels
first, Gaussians in chunks — what ``dpges export-web`` writes and the browser viewer streams.

Layout (little endian)::

    b"DPWEB001"                       8 bytes magic
    u32 n                             length of the header
    header                            n bytes of UTF-8 JSON, space-padded so the data starts at
                                      byte 12 + n, a multiple of 16; block offsets count from there
    blocks                            the surfel block(s), then the Gaussian chunks, each
                                      16-byte aligned: count x vec4 float32 (attribute a_g0:
                                      position + eps / opacity), then count x (vec4s - 1) x
                                      vec4 float16 (every other attribute, same order as the
                                      packed rows)

Header: ``{"format": "dpweb", "version": 1, "settings": {...render settings...},
"bounds": {"centre": [...], "radius": r}, "up": [...] | null, "cameras": [...],
"surfels": {"count", "sh_degree", "sb_lobes", "vec4s", "blocks": [{"offset", "count"}]},
"gaussians": {... same ...}}``; ``cameras`` holds up to 8 of the run's training cameras
(``R`` row-major world->camera, ``t``, ``fx``, ``fy``, ``cx``, ``cy``, ``width``, ``height``).

Quantisation (measured in ``tests/test_web_format.py``): positions and the eps/opacity column
stay float32 (a half float would move a point by ~1e-3 of the scene size); tangent axes,
quaternions, scales, SH coefficients and lobe parameters become float16 (relative error <=
2^-11 for magnitudes from 6.1e-5 to 65504, absolute error <= 3e-8 below; the rows were built
so that none needs the range half floats lack: scales, not covariances). A value beyond 65504
(e.g. a lobe exponent 4 exp(b~) with b~ > 9.6) is refused rather than written as inf. WebGL2 reads float16 attributes natively (gl.HALF_FLOAT): the
viewer uploads the blocks as they arrive, without converting them.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dpges.atomic import atomic_open
from dpges.scene.pack import PackedSet
from dpges.scene.params import SceneError
from dpges.scene.settings import RenderSettings

__all__ = ["MAGIC", "CHUNK", "write_dpweb", "read_dpweb", "quantise"]

MAGIC = b"DPWEB001"
CHUNK = 32768
"""Gaussians per block: the unit of progressive loading."""


def _align(n: int, a: int = 16) -> int:
    return (n + a - 1) // a * a


def _block_bytes(packed: PackedSet, rows: slice) -> bytes:
    d = packed.data[rows]
    first = np.ascontiguousarray(d[:, :4], dtype="<f4").tobytes()
    with np.errstate(over="ignore"):
        half = np.ascontiguousarray(d[:, 4:], dtype="<f2")
    if not np.isfinite(half).all():
        r, c = np.argwhere(~np.isfinite(half))[0]
        raise SceneError(f"row {rows.start + r}: packed value {d[r, 4 + c]:g} (column {4 + c}) is beyond the half-float "
                         "range of the web format (|x| <= 65504)")
    rest = half.tobytes()
    body = first + rest
    return body + b"\0" * (_align(len(body)) - len(body))


def quantise(packed: PackedSet) -> PackedSet:
    """The rows as the web format stores them (a_g0 float32, the rest through float16)."""
    d = packed.data.copy()
    d[:, 4:] = d[:, 4:].astype(np.float16).astype(np.float32)
    return PackedSet(data=d, sh_degree=packed.sh_degree, sb_lobes=packed.sb_lobes)


def _camera_json(cam) -> dict:
    return {"R": [float(v) for v in np.asarray(cam.R).reshape(-1)], "t": [float(v) for v in cam.t],
            "fx": float(cam.fx), "fy": float(cam.fy), "cx": float(cam.cx), "cy": float(cam.cy),
            "width": int(cam.width), "height": int(cam.height), "name": str(cam.image_name or "")}


def write_dpweb(path: Path, surfels: PackedSet, gaussians: PackedSet, settings: RenderSettings, *,
                bounds: tuple[np.ndarray, float], cameras: list | None = None, up=None, chunk: int = CHUNK) -> Path:
    """Write the web format atomically (module doc); returns the path."""
    header = {"format": "dpweb", "version": 1, "settings": asdict(settings),
              "bounds": {"centre": [float(c) for c in bounds[0]], "radius": float(bounds[1])},
              "up": None if up is None else [float(c) for c in up],
              "cameras": [_camera_json(c) for c in (cameras or [])[:8]]}
    sets = {"surfels": (surfels, max(surfels.count, 1)), "gaussians": (gaussians, chunk)}
    offset = 0  # relative to the data start, so the header's own length does not move them
    blocks = []
    for name, (p, step) in sets.items():
        entries = []
        for start in range(0, p.count, step):
            n = min(step, p.count - start)
            entries.append({"offset": offset, "count": n})
            blocks.append((p, slice(start, start + n)))
            offset += _align(n * 16 + n * (p.vec4s - 1) * 8)  # float32 a_g0, float16 the rest
        header[name] = {"count": p.count, "sh_degree": p.sh_degree, "sb_lobes": p.sb_lobes, "vec4s": p.vec4s,
                        "blocks": entries}
    text = json.dumps(header).encode()
    start = _align(len(MAGIC) + 4 + len(text))
    text = text + b" " * (start - len(MAGIC) - 4 - len(text))
    with atomic_open(path) as f:
        f.write(MAGIC + struct.pack("<I", len(text)) + text)
        for p, rows in blocks:
            f.write(_block_bytes(p, rows))
    return Path(path)


def read_dpweb(path: Path) -> tuple[dict, PackedSet, PackedSet]:
    """(header, surfels, Gaussians) of a web-format file, rows as float32 (for tests and tools)."""
    raw = Path(path).read_bytes()
    if raw[:8] != MAGIC:
        raise SceneError(f"{path}: not a dpges web-format file (no {MAGIC!r} magic)")
    (n,) = struct.unpack("<I", raw[8:12])
    try:
        header = json.loads(raw[12:12 + n])
    except ValueError as e:
        raise SceneError(f"{path}: unreadable header ({e})") from None
    sets = []
    for name in ("surfels", "gaussians"):
        h = header[name]
        v = h["vec4s"]
        rows = []
        for b in h["blocks"]:
            o, c = 12 + n + b["offset"], b["count"]
            if o + c * 16 + c * (v - 1) * 8 > len(raw):
                raise SceneError(f"{path}: truncated ({name} block at byte {o} runs past the end)")
            first = np.frombuffer(raw, "<f4", c * 4, o).reshape(c, 4)
            rest = np.frombuffer(raw, "<f2", c * (v - 1) * 4, o + c * 16).reshape(c, (v - 1) * 4)
            rows.append(np.concatenate([first, rest.astype(np.float32)], 1))
        data = np.concatenate(rows, 0) if rows else np.zeros((0, 4 * v), np.float32)
        sets.append(PackedSet(data=np.ascontiguousarray(data), sh_degree=h["sh_degree"], sb_lobes=h["sb_lobes"]))
    return header, sets[0], sets[1]


def settings_from_header(header: dict) -> RenderSettings:
    s = dict(header["settings"])
    if s.get("background") is not None:
        s["background"] = tuple(s["background"])
    return RenderSettings(**s)
