"""NeRF-Synthetic (Blender) reader: ``transforms_{train,test}.json`` + RGBA PNGs.

* Poses: ``transform_matrix`` is a Blender/OpenGL camera-to-world; converted once with
  :meth:`Camera.from_nerf_synthetic`.
* Focal: ``fx = fy = W / (2 tan(camera_angle_x / 2))`` with the *actual* width of the PNGs on
  disk, so downscaled copies of the dataset (JSONs unchanged) work; principal point at the centre.
  instant-ngp style ``fl_x/fl_y/cx/cy`` with ``w/h`` are honoured and scaled to the actual size.
* ``transforms_val.json`` is not loaded (3DGS/GES train on train and test on test).
* Initial points: ``points3d.ply`` if present, else ``num_random_points`` uniform in
  ``[-1.3, 1.3]^3`` with 3DGS's colours (``0.5 + C0 * U[0,1) / 255``: SH DC terms drawn in
  ``[0, 1/255)``, i.e. almost uniform grey).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Camera
from .dataset import DatasetError, SceneData, View, scene_extent
from .images import IMAGE_EXTENSIONS, ImageReadError, image_size

SPLITS = ("train", "test")
_SH_C0 = 0.28209479177387814
_RANDOM_BOX = 1.3


def _read_json(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise DatasetError(
            f"missing {path.name} in {path.parent}: a NeRF-Synthetic scene needs "
            f"transforms_train.json and transforms_test.json"
        )
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path} is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg}); "
                           f"fix or re-export the file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read {path}: {e}") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: top level must be a JSON object with 'frames' and 'camera_angle_x'")
    return meta


def _resolve_image(root: Path, file_path: str) -> tuple[Path, list[Path]]:
    """The image file for a frame's ``file_path`` (NeRF-Synthetic omits ``.png``), and the
    candidates tried (for the error message)."""
    p = root / file_path
    cands = [p] if p.suffix.lower() in IMAGE_EXTENSIONS else []
    cands += [p.with_name(p.name + ext) for ext in (".png", ".jpg", ".jpeg", ".PNG", ".JPG")]
    for c in cands:
        if c.is_file():
            return c, cands
    return cands[0], cands


def _image_name(file_path: str) -> str:
    """``./train/r_0.png`` -> ``train/r_0``: a stable name for logs and outputs."""
    p = Path(file_path)
    if p.suffix.lower() in IMAGE_EXTENSIONS:
        p = p.with_suffix("")
    return p.as_posix().removeprefix("./")


def _frame_matrix(frame: dict[str, Any], where: str) -> np.ndarray:
    m = frame.get("transform_matrix")
    try:
        M = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        M = np.zeros(0)
    if M.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(M)):
        raise DatasetError(f"{where}: 'transform_matrix' must be a finite 4x4 list of lists, got {m!r:.80}")
    return M


def _angle(meta: dict[str, Any], key: str, where: str) -> float | None:
    if key not in meta:
        return None
    try:
        v = float(meta[key])
    except (TypeError, ValueError):
        v = float("nan")
    if not 0.0 < v < math.pi:
        raise DatasetError(f"{where}: '{key}' must be a field of view in radians in (0, pi), got {meta[key]!r}")
    return v


def read_points_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz (N, 3) float32, rgb (N, 3) float32 in [0, 1])`` from a PLY vertex element with
    x, y, z and optional red, green, blue (uchar, or float in [0, 1]; grey 0.5 when absent)."""
    from plyfile import PlyData

    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        names = set(v.data.dtype.names or ())
    except KeyError:
        raise DatasetError(f"{path}: no 'vertex' element; write x, y, z (+ red, green, blue) vertices") from None
    except Exception as e:  # plyfile raises assorted errors on corrupt files
        raise DatasetError(f"cannot read point cloud {path}: {e}; re-create it (e.g. `dpges synth`) "
                           f"or delete it to start from random points") from None
    if not {"x", "y", "z"} <= names:
        raise DatasetError(f"{path}: vertices need x, y, z properties, found {sorted(names)}")
    xyz = np.stack([np.asarray(v[k], dtype=np.float32) for k in ("x", "y", "z")], -1)
    if {"red", "green", "blue"} <= names:
        cols = [np.asarray(v[k]) for k in ("red", "green", "blue")]
        if np.issubdtype(cols[0].dtype, np.integer):
            rgb = np.stack(cols, -1).astype(np.float32) / 255.0
        else:
            rgb = np.clip(np.stack(cols, -1).astype(np.float32), 0.0, 1.0)
    else:
        rgb = np.full_like(xyz, 0.5)
    if len(xyz) == 0:
        raise DatasetError(f"{path} has no points; delete it to start from random points")
    if not np.all(np.isfinite(xyz)):
        raise DatasetError(f"{path} contains NaN/inf coordinates")
    return xyz, rgb


def random_points(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """3DGS's synthetic-scene init: ``n`` points uniform in ``[-1.3, 1.3]^3``, colours
    ``0.5 + C0 * U[0,1)/255``.  ``n = 0`` gives an empty cloud (evaluation and rendering need none)."""
    if n < 0:
        raise DatasetError(f"num_random_points must be >= 0, got {n}")
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    rng = np.random.default_rng(seed)
    xyz = (rng.random((n, 3)) * (2 * _RANDOM_BOX) - _RANDOM_BOX).astype(np.float32)
    rgb = (0.5 + _SH_C0 * rng.random((n, 3)) / 255.0).astype(np.float32)
    return xyz, rgb


def read_nerf_synthetic(
    root: Path,
    *,
    downscale: int,
    background: tuple[float, float, float],
    num_random_points: int,
    seed: int,
    image_cache_mb: float,
) -> SceneData:
    """Read a NeRF-Synthetic scene folder; see the module docstring for the conventions."""
    metas = {s: _read_json(root / f"transforms_{s}.json") for s in SPLITS}

    # Pass 1: resolve every file first, so one error lists all missing images.
    entries: dict[str, list[tuple[dict[str, Any], Path, str]]] = {}
    missing: list[str] = []
    for split, meta in metas.items():
        jpath = root / f"transforms_{split}.json"
        frames = meta.get("frames")
        if not isinstance(frames, list):
            raise DatasetError(f"{jpath}: missing 'frames' list")
        if not frames:
            raise DatasetError(f"{jpath}: the {split} split is empty ('frames' is []); add frames or fix the file")
        entries[split] = []
        for k, fr in enumerate(frames):
            where = f"{jpath} frame {k}"
            if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
                raise DatasetError(f"{where}: each frame needs a string 'file_path'")
            img, cands = _resolve_image(root, fr["file_path"])
            if not img.is_file():
                missing.append(f"{fr['file_path']} (tried {', '.join(c.name for c in cands[:2])})")
            entries[split].append((fr, img, where))
    if missing:
        shown = "; ".join(missing[:10]) + (f"; ... {len(missing) - 10} more" if len(missing) > 10 else "")
        raise DatasetError(f"{len(missing)} image(s) named in {root}/transforms_*.json are missing on disk: {shown}")

    sizes: dict[tuple[int, int], list[Path]] = {}
    for split in SPLITS:
        for _, img, _ in entries[split]:
            try:
                sizes.setdefault(image_size(img), []).append(img)
            except ImageReadError as e:
                raise DatasetError(str(e)) from None
    if len(sizes) > 1:
        desc = "; ".join(f"{w}x{h}: {len(ps)} file(s), e.g. {ps[0].relative_to(root)}" for (w, h), ps in sizes.items())
        raise DatasetError(f"images in {root} have mismatched sizes ({desc}); all views of a NeRF-Synthetic "
                           f"scene must share one size (re-export or resize them all)")
    (W, H), = sizes.keys()
    out_w, out_h = max(1, round(W / downscale)), max(1, round(H / downscale))

    splits: dict[str, list[View]] = {}
    for split in SPLITS:
        meta = metas[split]
        jpath = root / f"transforms_{split}.json"
        ax = _angle(meta, "camera_angle_x", str(jpath))
        ay = _angle(meta, "camera_angle_y", str(jpath))
        views = []
        for k, (fr, img, where) in enumerate(entries[split]):
            M = _frame_matrix(fr, where)
            name = _image_name(fr["file_path"])
            try:
                if "fl_x" in meta and "w" in meta:
                    # instant-ngp intrinsics are for an image of meta w x h: scale to the file's size.
                    sx, sy = W / float(meta["w"]), H / float(meta.get("h", H))
                    pose = Camera.from_nerf_synthetic(M, 1.0, W, H)  # pose only; intrinsics below
                    cam = Camera(R=pose.R, t=pose.t,
                                 fx=float(meta["fl_x"]) * sx,
                                 fy=float(meta.get("fl_y", meta["fl_x"])) * sy,
                                 cx=float(meta.get("cx", 0.5 * float(meta["w"]))) * sx,
                                 cy=float(meta.get("cy", 0.5 * float(meta.get("h", H)))) * sy,
                                 width=W, height=H, background=background, image_name=name)
                else:
                    if ax is None:
                        raise DatasetError(f"{jpath}: missing 'camera_angle_x' (horizontal field of view, radians)")
                    cam = Camera.from_nerf_synthetic(M, ax, W, H, camera_angle_y=ay,
                                                     background=background, image_name=name)
            except ValueError as e:
                if isinstance(e, DatasetError):
                    raise
                raise DatasetError(f"{where}: {e}") from None
            if (out_w, out_h) != (W, H):
                cam = cam.resized(out_w, out_h)
            stem = img.with_suffix("")
            depth = stem.with_name(stem.name + "_depth.npy")
            normal = stem.with_name(stem.name + "_normal.npy")
            views.append(View(camera=cam, image_path=img, index=k,
                              depth_path=depth if depth.is_file() else None,
                              normal_path=normal if normal.is_file() else None))
        splits[split] = views

    ply = root / "points3d.ply"
    points, colors = read_points_ply(ply) if ply.is_file() else random_points(num_random_points, seed)
    return SceneData(
        root=root,
        kind="nerf_synthetic",
        train=splits["train"],
        test=splits["test"],
        points=points,
        colors=colors,
        background=background,
        bounded=True,
        scene_extent=scene_extent([v.camera for v in splits["train"]]),
        image_cache_mb=image_cache_mb,
    )
