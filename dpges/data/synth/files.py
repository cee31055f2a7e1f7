"""Atomic file writes and the ownership check of a synth output folder."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np

from dpges.atomic import atomic_write_bytes

from .config import SynthError

GENERATOR = "dpges synth"
TOP_LEVEL = {"scene.json", "transforms_train.json", "transforms_val.json", "transforms_test.json",
             "points3d.ply", "mesh_gt.ply", "train", "test"}
VIEW_FILE = re.compile(r"^r_\d+(\.png|_depth\.npy|_normal\.npy)$")
TEMP_FILE = re.compile(r"^\.synth-tmp-")


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp files are named ``.synth-tmp-*``, see TEMP_FILE)."""
    atomic_write_bytes(path, data, temp_prefix=".synth-tmp-")


def write_json(path: Path, obj) -> None:
    write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def write_png(path: Path, rgba: np.ndarray) -> None:
    """(H, W, 4) uint8 -> RGBA PNG (fixed compression settings, so equal pixels give equal bytes)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgba, dtype=np.uint8), mode="RGBA").save(buf, format="PNG", compress_level=6)
    write_bytes(path, buf.getvalue())


def write_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    write_bytes(path, buf.getvalue())


def write_ply(path: Path, xyz: np.ndarray, rgb_u8: np.ndarray, normals: np.ndarray) -> None:
    """Binary little-endian PLY, element ``vertex`` with float x, y, z, nx, ny, nz and uchar
    red, green, blue (the COLMAP/3DGS ``points3d.ply`` layout)."""
    from plyfile import PlyData, PlyElement

    n = len(xyz)
    v = np.empty(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
                           ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, name in enumerate("xyz"):
        v[name] = xyz[:, k]
        v["n" + name] = normals[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        v[name] = rgb_u8[:, k]
    buf = io.BytesIO()
    PlyData([PlyElement.describe(v, "vertex")], byte_order="<").write(buf)
    write_bytes(path, buf.getvalue())


def write_mesh_ply(path: Path, positions: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> None:
    """Binary little-endian triangle-mesh PLY: element ``vertex`` (float x, y, z, nx, ny, nz) and
    element ``face`` (uchar-counted int ``vertex_indices``), the layout Open3D, trimesh and MeshLab read."""
    from plyfile import PlyData, PlyElement

    v = np.empty(len(positions), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"),
                                        ("nz", "f4")])
    for k, name in enumerate("xyz"):
        v[name] = positions[:, k]
        v["n" + name] = normals[:, k]
    f = np.empty(len(triangles), dtype=[("vertex_indices", "i4", (3,))])
    f["vertex_indices"] = triangles.astype(np.int32)
    buf = io.BytesIO()
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face", len_types={"vertex_indices": "u1"})],
            byte_order="<").write(buf)
    write_bytes(path, buf.getvalue())


def _is_synth_folder(out: Path) -> bool:
    try:
        meta = json.loads((out / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("generator") == GENERATOR


def foreign_entries(out: Path) -> list[str]:
    """Entries of ``out`` that a synth run would not have written (relative paths, sorted)."""
    bad = []
    for p in sorted(out.iterdir()):
        if TEMP_FILE.match(p.name):
            continue
        if p.name not in TOP_LEVEL:
            bad.append(p.name)
        elif p.name in ("train", "test"):
            if not p.is_dir():
                bad.append(p.name)
                continue
            bad += [f"{p.name}/{q.name}" for q in sorted(p.iterdir())
                    if not (VIEW_FILE.match(q.name) or TEMP_FILE.match(q.name))]
        elif p.is_dir():
            bad.append(p.name + "/")
    return bad


def prepare_folder(out: Path, overwrite: bool) -> None:
    """Create ``out`` or check that it is safe to write into.

    Safe: missing, empty, or a previous synth output (``scene.json`` with our generator tag and
    nothing else but synth files). Anything else needs ``overwrite``; even then only synth
    file names are written or removed, never the foreign files.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SynthError(f"synth: {out} exists and is not a folder; pass another OUT_DIR")
    out.mkdir(parents=True, exist_ok=True)
    if overwrite or not any(out.iterdir()):
        return
    foreign = foreign_entries(out)
    if not _is_synth_folder(out) or foreign:
        shown = ", ".join(foreign[:5]) + (" ..." if len(foreign) > 5 else "")
        why = f"it holds files dpges synth did not write ({shown})" if foreign else \
            "it has no scene.json from dpges synth"
        raise SynthError(f"synth: refusing to write into {out}: {why}. Pass an empty or new folder, "
                         "or --overwrite to write the synth files anyway (other files are left alone).")


def remove_stale(out: Path, keep: set[str]) -> list[str]:
    """Delete per-view synth files in train/ and test/ not in ``keep`` (relative paths), e.g. left
    by an earlier run with more views or with depth maps; also our own leftover temp files."""
    removed = []
    for split in ("train", "test"):
        d = out / split
        if not d.is_dir():
            continue
        for q in sorted(d.iterdir()):
            rel = f"{split}/{q.name}"
            if (VIEW_FILE.match(q.name) and rel not in keep) or TEMP_FILE.match(q.name):
                q.unlink()
                removed.append(rel)
    for q in sorted(out.iterdir()):
        if TEMP_FILE.match(q.name):
            q.unlink()
            removed.append(q.name)
    return removed
