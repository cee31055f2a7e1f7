"""LLFF reader: ``poses_bounds.npy`` + ``images/`` (or ``images_N/``), for LLFF releases without
a COLMAP model (a COLMAP ``sparse/`` model, when present, is preferred by layout detection).

``poses_bounds.npy`` is an (N, 17) float array, one row per image in the order of the sorted
image file names (LLFF's ``imgs2poses``): a 3x5 matrix flattened row by row, then the near and
far scene depth of that view. The 3x5 matrix is ``[R | c | hwf]``:

* ``R`` = camera-to-world rotation whose columns are the camera's (down, right, backwards) axes
  in world coordinates, so the OpenCV (right, down, forward) axes are ``(R[:,1], R[:,0], -R[:,2])``;
* ``c`` = camera centre; ``hwf`` = height, width, focal length in pixels of the images the poses
  were made for (the principal point is the image centre).

Intrinsics are scaled to the files on disk (``images_N``), then by ``1 / downscale``. LLFF
ships no point cloud: the initial points are ``num_random_points`` drawn in the views' frusta
between the near and far bounds (inverse depth uniform), grey (see :func:`frustum_points`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .camera import Camera
from .dataset import DatasetError, SceneData, scene_extent, split_views
from .images import ImageReadError, image_size, list_images


def frustum_points(cameras: Sequence[Camera], near: np.ndarray, far: np.ndarray, n: int,
                   seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random points seen by the cameras: a random camera ``k``, a random pixel, depth with
    ``1/z`` uniform in ``[1/far_k, 1/near_k]`` (forward-facing captures are dense near the
    cameras); colour grey 0.5. Returns ``(xyz (n, 3) float32, rgb (n, 3) float32)``."""
    if n <= 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    rng = np.random.default_rng(seed)
    k = rng.integers(0, len(cameras), n)
    out = np.empty((n, 3))
    for j, cam in enumerate(cameras):
        sel = np.nonzero(k == j)[0]
        if not len(sel):
            continue
        uv = rng.random((len(sel), 2)) * [cam.width, cam.height]
        inv = rng.uniform(1.0 / far[j], 1.0 / near[j], len(sel))
        out[sel] = cam.unproject(uv, 1.0 / inv)
    return out.astype(np.float32), np.full((n, 3), 0.5, np.float32)


def read_llff(root: Path, *, downscale: int, background: tuple[float, float, float], image_cache_mb: float,
              images: str | None, test_every: int, num_random_points: int, seed: int) -> SceneData:
    """Read an LLFF scene (see the module docstring)."""
    from .colmap_reader import _image_folder

    path = root / "poses_bounds.npy"
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"cannot read {path}: {e}; it should be LLFF's (N, 17) float array") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0 or not np.all(np.isfinite(arr)):
        raise DatasetError(f"{path}: expected a finite (N, 17) array (3x5 pose + near, far per image), got shape "
                           f"{arr.shape}")
    folder, resample = _image_folder(root, images, downscale)
    files = list_images(folder)
    if len(files) != len(arr):
        raise DatasetError(f"{path} has {len(arr)} poses but {folder} holds {len(files)} image(s); LLFF pairs "
                           f"them in sorted-name order, so the counts must match")
    poses = arr[:, :15].reshape(-1, 3, 5).astype(np.float64)
    bounds = arr[:, 15:17].astype(np.float64)
    if np.any(bounds <= 0) or np.any(bounds[:, 1] <= bounds[:, 0]):
        raise DatasetError(f"{path}: near/far bounds (columns 16, 17) must satisfy 0 < near < far")
    views = []
    for i, (P, f) in enumerate(zip(poses, files)):
        H, W, focal = P[:, 4]
        Rl, c = P[:, :3], P[:, 3]
        Rc2w = np.stack([Rl[:, 1], Rl[:, 0], -Rl[:, 2]], 1)  # OpenCV axes (right, down, forward)
        try:
            w_disk, h_disk = image_size(f)
        except ImageReadError as e:
            raise DatasetError(str(e)) from None
        if W <= 0 or H <= 0 or abs(w_disk / W - h_disk / H) > 1.0 / min(w_disk, h_disk) + 1e-9:
            raise DatasetError(f"{f} is {w_disk}x{h_disk} but row {i} of {path} is for {W:g}x{H:g} images (another "
                               f"aspect ratio); use the images the poses were made for")
        try:
            R = Rc2w.T
            cam = Camera(R=R, t=-R @ c, fx=focal, fy=focal, cx=0.5 * W, cy=0.5 * H, width=round(W), height=round(H),
                         background=background, image_name=f.relative_to(folder).as_posix(),
                         meta={"near": float(bounds[i, 0]), "far": float(bounds[i, 1])})
        except ValueError as e:
            raise DatasetError(f"{path}: row {i} ({f.name}): {e}") from None
        if (w_disk, h_disk) != (cam.width, cam.height):
            cam = cam.resized(w_disk, h_disk)
        if resample > 1:
            cam = cam.resized(max(1, round(w_disk / resample)), max(1, round(h_disk / resample)))
        views.append((cam, f))
    train, test = split_views(views, test_every, root)
    cams = [c for c, _ in views]
    xyz, rgb = frustum_points(cams, bounds[:, 0], bounds[:, 1], num_random_points, seed)
    return SceneData(root=root, kind="llff", train=train, test=test, points=xyz, colors=rgb, background=background,
                     bounded=False, scene_extent=scene_extent([v.camera for v in train]),
                     image_cache_mb=image_cache_mb)
