"""Nerfstudio / instant-ngp reader: one ``transforms.json`` (what ``ns-process-data`` and phone
capture apps write).

* Frames: ``file_path`` (relative to the scene folder), ``transform_matrix`` = camera-to-world in
  OpenGL camera axes (+y up, +z backwards; converted once as for NeRF-Synthetic), optional
  ``mask_path`` (0 = not part of the scene; multiplies the alpha, so masked pixels count as the
  background colour).
* Intrinsics per frame or for the whole scene (a frame's own keys win): ``fl_x``, ``fl_y``,
  ``cx``, ``cy``, ``w``, ``h`` (pixels of a ``w x h`` image; scaled to the files on disk), or
  instant-ngp's ``camera_angle_x`` / ``camera_angle_y``.
* ``camera_model``: ``OPENCV`` (default; ``k1 k2 p1 p2``, plus ``k3 k4`` -> COLMAP's
  FULL_OPENCV), ``OPENCV_FISHEYE`` (``k1..k4``) or ``PINHOLE``. Non-zero distortion is removed
  with the COLMAP undistorter into a cached copy, as for COLMAP scenes
  (:mod:`dpges.data.undistort`); masks with distortion are refused (not undistorted yet).
* Split: frames sorted by ``file_path``, every ``test_every``-th a test view (``llffhold``).
* Initial points: ``ply_file_path`` (Nerfstudio's SfM cloud in the same frame as the poses) when
  given, else ``num_random_points`` in the views' frusta (:func:`dpges.data.llff_reader.frustum_points`)
  between 0.05 and 2 x the cameras' distance to the point they look at.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Camera
from .dataset import DatasetError, SceneData, scene_extent, split_views
from .images import ImageReadError, image_size

DIST_KEYS = {"OPENCV": ("k1", "k2", "p1", "p2"), "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4"), "PINHOLE": ()}
FULL_OPENCV_KEYS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


def _read(path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path} is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read {path}: {e}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise DatasetError(f"{path}: expected a JSON object with a non-empty 'frames' list")
    return meta


def _num(d: dict, key: str, where: str) -> float:
    try:
        v = float(d[key])
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: '{key}' must be a number, got {d[key]!r}") from None
    if not np.isfinite(v):
        raise DatasetError(f"{where}: '{key}' must be finite, got {d[key]!r}")
    return v


def _intrinsics(meta: dict, fr: dict, w_disk: int, h_disk: int, where: str) -> tuple[str, list[float], int, int]:
    """``(COLMAP model name, COLMAP params, width, height)`` of a frame, at the file's size."""
    def get(key):
        return fr[key] if key in fr else meta.get(key)

    merged = {k: get(k) for k in ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
                                  "camera_model", *FULL_OPENCV_KEYS) if get(k) is not None}
    W = _num(merged, "w", where) if "w" in merged else float(w_disk)
    H = _num(merged, "h", where) if "h" in merged else float(h_disk)
    if abs(w_disk / W - h_disk / H) > 1.0 / min(w_disk, h_disk) + 1e-9:
        raise DatasetError(f"{where}: the image is {w_disk}x{h_disk} but the intrinsics are for {W:g}x{H:g} "
                           f"(another aspect ratio); fix 'w'/'h' or use the images the poses were made for")
    sx, sy = w_disk / W, h_disk / H
    if "fl_x" in merged:
        fx = _num(merged, "fl_x", where)
        fy = _num(merged, "fl_y", where) if "fl_y" in merged else fx
    elif "camera_angle_x" in merged:
        fx = 0.5 * W / np.tan(0.5 * _num(merged, "camera_angle_x", where))
        fy = 0.5 * H / np.tan(0.5 * _num(merged, "camera_angle_y", where)) if "camera_angle_y" in merged else fx
    else:
        raise DatasetError(f"{where}: no focal length: give 'fl_x' (pixels) or 'camera_angle_x' (radians)")
    cx = _num(merged, "cx", where) if "cx" in merged else 0.5 * W
    cy = _num(merged, "cy", where) if "cy" in merged else 0.5 * H
    model = str(merged.get("camera_model", "OPENCV"))
    if model not in DIST_KEYS:
        raise DatasetError(f"{where}: camera_model {model!r} is not supported; use one of {sorted(DIST_KEYS)} "
                           f"(equirectangular captures cannot be rendered with pinhole cameras)")
    fx, fy, cx, cy = fx * sx, fy * sy, cx * sx, cy * sy
    dist = {k: _num(merged, k, where) if k in merged else 0.0 for k in FULL_OPENCV_KEYS}
    if model == "OPENCV_FISHEYE":
        return "OPENCV_FISHEYE", [fx, fy, cx, cy] + [dist[k] for k in ("k1", "k2", "k3", "k4")], w_disk, h_disk
    if model == "OPENCV" and any(dist[k] for k in ("k3", "k4", "k5", "k6")):
        return "FULL_OPENCV", [fx, fy, cx, cy] + [dist[k] for k in FULL_OPENCV_KEYS], w_disk, h_disk
    if model == "OPENCV" and any(dist[k] for k in DIST_KEYS["OPENCV"]):
        return "OPENCV", [fx, fy, cx, cy] + [dist[k] for k in DIST_KEYS["OPENCV"]], w_disk, h_disk
    return "PINHOLE", [fx, fy, cx, cy], w_disk, h_disk


def _pose(M: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        pose = Camera.from_nerf_synthetic(M, 1.0, 2, 2)  # the pose only (OpenGL c2w -> OpenCV w2c)
    except ValueError as e:
        raise DatasetError(f"{where}: {e}") from None
    return pose.R, pose.t


def read_nerfstudio(root: Path, *, downscale: int, background: tuple[float, float, float], image_cache_mb: float,
                    test_every: int, undistort: Any, undistort_dir: Any, num_random_points: int,
                    seed: int) -> SceneData:
    """Read a Nerfstudio ``transforms.json`` scene (see the module docstring)."""
    from .colmap_reader import _undistort_mode
    from .nerf_synthetic import _frame_matrix, _resolve_image, read_points_ply

    path = root / "transforms.json"
    meta = _read(path)
    mode, und_dir = _undistort_mode(undistort, undistort_dir)
    frames = sorted(meta["frames"], key=lambda fr: str(fr.get("file_path", "")) if isinstance(fr, dict) else "")
    entries = []  # (name, image path, mask path, R, t, model, params, w, h)
    missing = []
    for k, fr in enumerate(frames):
        where = f"{path} frame {k}"
        if not isinstance(fr, dict) or "file_path" not in fr:
            raise DatasetError(f"{where}: each frame needs 'file_path' and 'transform_matrix'")
        img, _ = _resolve_image(root, str(fr["file_path"]))
        if not img.is_file():
            missing.append(str(fr["file_path"]))
            continue
        where = f"{path} frame {fr['file_path']}"
        try:
            w_disk, h_disk = image_size(img)
        except ImageReadError as e:
            raise DatasetError(str(e)) from None
        mask = None
        if fr.get("mask_path"):
            mask = root / str(fr["mask_path"])
            if not mask.is_file():
                raise DatasetError(f"{where}: mask {mask} does not exist")
        R, t = _pose(_frame_matrix(fr, where), where)
        model, params, w, h = _intrinsics(meta, fr, w_disk, h_disk, where)
        entries.append((img.relative_to(root).as_posix(), img, mask, R, t, model, params, w, h))
    if missing:
        shown = ", ".join(missing[:10]) + (f", ... {len(missing) - 10} more" if len(missing) > 10 else "")
        raise DatasetError(f"{len(missing)} of {len(frames)} images named in {path} are missing: {shown}")
    names = [e[0] for e in entries]
    if len(set(names)) != len(names):
        raise DatasetError(f"{path}: several frames use the same image file")

    distorted = sorted({e[5] for e in entries if e[5] != "PINHOLE"})
    if distorted:
        if mode == "never":
            raise DatasetError(f"{path} has lens distortion ({', '.join(distorted)}) and --undistort never was given; "
                               f"use --undistort auto (writes an undistorted copy to {root / 'undistorted'})")
        if any(e[2] is not None for e in entries):
            raise DatasetError(f"{path}: frames with masks and lens distortion are not supported (the masks would "
                               f"need undistorting too); undistort the images and masks first")
        entries = _undistorted_entries(root, path, entries, und_dir)

    views = []
    for name, img, mask, R, t, _model, (fx, fy, cx, cy), w, h in entries:
        try:
            cam = Camera(R=R, t=t, fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h, background=background,
                         image_name=name)
        except ValueError as e:
            raise DatasetError(f"{path} frame {name}: {e}") from None
        if downscale > 1:
            cam = cam.resized(max(1, round(w / downscale)), max(1, round(h / downscale)))
        views.append((cam, img, mask))
    train, test = split_views([(c, p) for c, p, _ in views], test_every, root)
    masks = {str(p): m for _, p, m in views}
    for v in train + test:
        v.mask_path = masks[str(v.image_path)]
    cams = [c for c, _, _ in views]
    if meta.get("ply_file_path"):
        ply = root / str(meta["ply_file_path"])
        if not ply.is_file():
            raise DatasetError(f"{path}: ply_file_path {ply} does not exist")
        xyz, rgb = read_points_ply(ply)
    else:
        from .llff_reader import frustum_points

        d = _look_distance(cams)
        xyz, rgb = frustum_points(cams, np.full(len(cams), 0.05 * d), np.full(len(cams), 2.0 * d),
                                  num_random_points, seed)
    return SceneData(root=root, kind="nerfstudio", train=train, test=test, points=xyz, colors=rgb,
                     background=background, bounded=False, scene_extent=scene_extent([v.camera for v in train]),
                     image_cache_mb=image_cache_mb)


def _look_distance(cams: list[Camera]) -> float:
    """Median distance of the cameras to the point closest to all their optical axes (least
    squares); the extent of the camera centres when the axes are parallel."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cams:
        d = c.R[2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.center
    centres = np.stack([c.center for c in cams])
    if np.linalg.cond(A) > 1e8:
        return max(float(np.ptp(centres, 0).max()), 1.0)
    target = np.linalg.solve(A, b)
    return max(float(np.median(np.linalg.norm(centres - target, axis=1))), 1e-3)


def _undistorted_entries(root: Path, path: Path, entries: list, und_dir: Path | None) -> list:
    """Undistort via a COLMAP model built from the frames; entries with PINHOLE intrinsics and the
    undistorted image files."""
    import pycolmap

    from .undistort import default_cache_dir, fingerprint, undistorted_scene

    rec = pycolmap.Reconstruction()
    for i, (name, _img, _m, R, t, model, params, w, h) in enumerate(entries):
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=i + 1, model=model, width=w, height=h,
                                                        params=params))
        q = pycolmap.Rotation3d(R)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i + 1, image_id=i + 1),
                                         pycolmap.Rigid3d(q, t))
    files = {e[0]: e[1] for e in entries}
    fp = fingerprint([path], files, {"source": str(path.resolve())})
    dest = und_dir if und_dir is not None else default_cache_dir(root, root / "images")
    und = undistorted_scene(rec, root, dest, fp, what=str(root))
    urec = pycolmap.Reconstruction(str(und / "sparse" / "0"))
    by_name = {im.name: urec.cameras[im.camera_id] for im in urec.images.values()}
    out = []
    for name, _img, _m, R, t, _model, _p, _w, _h in entries:
        c = by_name[name]
        out.append((name, und / "images" / name, None, R, t, "PINHOLE",
                    [c.focal_length_x, c.focal_length_y, c.principal_point_x, c.principal_point_y], c.width, c.height))
    return out
