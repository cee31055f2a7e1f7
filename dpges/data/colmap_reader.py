"""COLMAP scene reader: ``images/`` (or ``images_2/4/8``) + ``sparse/0`` (binary or text).

* The model is read with ``pycolmap.Reconstruction(path)``; registered images are sorted by
  name and every ``test_every``-th (index % n == 0) is a test view (3DGS/LLFF ``llffhold``).
* PINHOLE and SIMPLE_PINHOLE cameras are used as they are (COLMAP's pixel convention is ours:
  OpenCV axes, pixel centres at integer + 0.5). Distortion models with all distortion
  parameters zero count as pinhole. Others (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV, the
  fisheye models, ...) are undistorted automatically into a cached copy
  (:mod:`dpges.data.undistort`) unless ``undistort="never"``.
* Intrinsics are scaled to the size of the image files actually on disk (``images_N``), then
  by ``1 / downscale`` when the images are resampled in memory.
* Initial points: ``points3D`` with their colours.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

# PIL must be loaded before pycolmap: pycolmap's module exports its own zlib symbols, and PIL
# loaded after it crashes (free(): invalid pointer) when writing PNGs.
import PIL.Image  # noqa: F401

from .camera import Camera
from .dataset import DatasetError, SceneData, scene_extent, split_views
from .images import IMAGE_EXTENSIONS, ImageReadError, image_size

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def import_pycolmap() -> Any:
    """Import pycolmap after PIL (see the note above) with a helpful error if it is missing."""
    try:
        import pycolmap
    except ImportError as e:  # pragma: no cover - pycolmap is a dependency
        raise DatasetError(f"reading COLMAP scenes needs pycolmap (`pip install pycolmap`): {e}") from None
    return pycolmap


def find_sparse_model(root: Path) -> Path:
    """``root/sparse/0`` or, for flat layouts, ``root/sparse`` holding cameras.bin|txt."""
    sparse = root / "sparse"
    for cand in (sparse / "0", sparse):
        if any((cand / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return cand
    subs = sorted(p.name for p in sparse.iterdir()) if sparse.is_dir() else []
    raise DatasetError(
        f"no COLMAP model in {sparse}: expected {sparse / '0'}/cameras.bin (or .txt) with images and "
        f"points3D; found {subs or 'nothing'}. Run `dpges colmap IMAGES_DIR OUT_DIR` to make one."
    )


def unknown_camera_models(model_dir: Path) -> tuple[Path, list[str]] | None:
    """``(cameras file, unknown model names or ids)`` when the model names camera models pycolmap
    does not know (read from cameras.txt, or the model ids of cameras.bin), else None."""
    import struct

    pycolmap = import_pycolmap()
    known = {k: int(v) for k, v in pycolmap.CameraModelId.__members__.items() if k != "INVALID"}
    txt, binf = model_dir / "cameras.txt", model_dir / "cameras.bin"
    if txt.is_file():
        bad = []
        for line in txt.read_text(errors="replace").splitlines():
            parts = line.split()
            if parts and not parts[0].startswith("#") and len(parts) > 1 and parts[1] not in known:
                bad.append(parts[1])
        return (txt, sorted(set(bad))) if bad else None
    if binf.is_file():
        nparams = {v: len(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId(v), 1.0, 2, 2).params)
                   for v in known.values()}
        data = binf.read_bytes()
        try:
            (n,), off = struct.unpack_from("<Q", data, 0), 8
            for _ in range(n):
                _cid, mid = struct.unpack_from("<ii", data, off)
                if mid not in nparams:
                    return binf, [f"id {mid}"]
                off += 8 + 16 + 8 * nparams[mid]
        except struct.error:
            return None
    return None


def read_reconstruction(model_dir: Path) -> Any:
    pycolmap = import_pycolmap()
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with its C++ check text
        unknown = unknown_camera_models(model_dir)
        if unknown is not None:
            known = [k for k in pycolmap.CameraModelId.__members__ if k != "INVALID"]
            raise DatasetError(f"{unknown[0]}: unknown camera model {', '.join(unknown[1])}; COLMAP's models are "
                               f"{', '.join(known)}") from None
        raise DatasetError(
            f"cannot read the COLMAP model in {model_dir}: {e}. The files may be truncated or from an "
            f"incompatible writer; re-export them (`colmap model_converter`) or re-run SfM."
        ) from None
    spherical = sorted({c.model.name for c in rec.cameras.values() if c.is_spherical()})
    if spherical:
        raise DatasetError(f"{model_dir}: camera model(s) {', '.join(spherical)} are spherical (360-degree) and cannot "
                           f"be undistorted to pinhole images; use perspective photos or cut the panoramas into views")
    return rec


def _is_effectively_pinhole(cam: Any) -> bool:
    """PINHOLE/SIMPLE_PINHOLE, or a perspective model whose distortion terms are all zero.
    (A zero-parameter fisheye model is still a fisheye projection, hence the first test.)"""
    if cam.model.name in PINHOLE_MODELS:
        return True
    return bool(cam.is_perspective_pinhole() and cam.is_undistorted())


def _image_index(folder: Path) -> dict[str, Path]:
    """All image files below ``folder`` by their relative posix path."""
    out = {}
    for dirpath, _, files in os.walk(folder):
        for f in files:
            if Path(f).suffix.lower() in IMAGE_EXTENSIONS:
                p = Path(dirpath) / f
                out[p.relative_to(folder).as_posix()] = p
    return out


def match_image_names(names: list[str], folder: Path) -> dict[str, Path]:
    """Map COLMAP image names to files in ``folder``.

    Tried in order: the exact relative path; the same path ignoring case; the same stem with any
    image extension (``images_4`` copies are sometimes re-encoded as PNG) when that is unique.
    Raises DatasetError listing the names that match nothing.
    """
    index = _image_index(folder)
    lower: dict[str, list[Path]] = {}
    stems: dict[str, list[Path]] = {}
    for rel, p in index.items():
        lower.setdefault(rel.lower(), []).append(p)
        stems.setdefault(str(Path(rel).with_suffix("")).lower(), []).append(p)
    found: dict[str, Path] = {}
    missing = []
    for n in names:
        key = Path(n).as_posix()
        if key in index:
            found[n] = index[key]
        elif len(lower.get(key.lower(), [])) == 1:
            found[n] = lower[key.lower()][0]
        elif len(stems.get(str(Path(key).with_suffix("")).lower(), [])) == 1:
            found[n] = stems[str(Path(key).with_suffix("")).lower()][0]
        else:
            missing.append(n)
    if missing:
        shown = ", ".join(missing[:10]) + (f", ... {len(missing) - 10} more" if len(missing) > 10 else "")
        have = sorted(index)[:5]
        raise DatasetError(
            f"{len(missing)} of {len(names)} images of the COLMAP model are missing in {folder}: {shown}. "
            f"The folder has {len(index)} image file(s){' (e.g. ' + ', '.join(have) + ')' if have else ''}; "
            f"pass the right folder with --images NAME or copy the missing files."
        )
    return found


def _image_folder(root: Path, images: str | None, downscale: int) -> tuple[Path, int]:
    """The image folder and the remaining in-memory downscale factor."""
    if images is not None:
        folder = root / images
        if not folder.is_dir():
            others = sorted(p.name for p in root.glob("images*") if p.is_dir())
            raise DatasetError(f"image folder {folder} does not exist; --images names a folder inside {root}"
                               f"{' (found ' + ', '.join(others) + ')' if others else ''}")
        return folder, downscale
    if downscale > 1 and (root / f"images_{downscale}").is_dir():
        return root / f"images_{downscale}", 1
    folder = root / "images"
    if not folder.is_dir():
        others = sorted(p.name for p in root.glob("images*") if p.is_dir())
        raise DatasetError(f"COLMAP scene {root} has no images/ folder"
                           f"{'; found ' + ', '.join(others) + ' (pass --images NAME)' if others else ''}")
    return folder, downscale


def _undistort_mode(undistort: bool | str | Path, undistort_dir: str | Path | None) -> tuple[str, Path | None]:
    """``(auto|never, folder or None)``; True/False and a path are the older spellings."""
    if undistort is True:
        return "auto", None if undistort_dir is None else Path(undistort_dir)
    if undistort is False:
        return "never", None
    if isinstance(undistort, str) and undistort in ("auto", "never"):
        return undistort, None if undistort_dir is None else Path(undistort_dir)
    if isinstance(undistort, (str, Path)):
        return "auto", Path(undistort)
    raise DatasetError(f"undistort must be 'auto' or 'never', got {undistort!r}")


def read_colmap(
    root: Path,
    *,
    downscale: int,
    background: tuple[float, float, float],
    image_cache_mb: float,
    images: str | None,
    test_every: int,
    undistort: bool | str | Path = "auto",
    undistort_dir: str | Path | None = None,
) -> SceneData:
    """Read a COLMAP scene folder; see the module docstring for the conventions."""
    if isinstance(test_every, bool) or not isinstance(test_every, (int, np.integer)) or test_every < 0:
        raise DatasetError(f"test_every must be an integer >= 0 (0 = no test split), got {test_every!r}")
    mode, und_dir = _undistort_mode(undistort, undistort_dir)
    model_dir = find_sparse_model(root)
    rec = read_reconstruction(model_dir)
    folder, resample = _image_folder(root, images, downscale)

    regs = [im for im in rec.images.values() if im.has_pose]
    if not regs:
        raise DatasetError(f"{model_dir} has no registered images (no poses); re-run SfM")
    regs.sort(key=lambda im: im.name)
    files = match_image_names([im.name for im in regs], folder)
    sizes: dict[str, tuple[int, int]] = {}
    for im in regs:
        try:
            sizes[im.name] = image_size(files[im.name])
        except ImageReadError as e:
            raise DatasetError(str(e)) from None

    distorted = sorted({rec.cameras[im.camera_id].model.name for im in regs
                        if not _is_effectively_pinhole(rec.cameras[im.camera_id])})
    if distorted:
        if mode == "never":
            raise DatasetError(
                f"{model_dir} uses camera model(s) {', '.join(distorted)} with lens distortion, which dpges does "
                f"not model, and --undistort never was given; use --undistort auto (writes an undistorted copy "
                f"to {root / 'undistorted'}, or to --undistort-dir). Supported as is: {', '.join(PINHOLE_MODELS)}."
            )
        from .undistort import default_cache_dir, fingerprint, model_files, prepare_for_undistortion, undistorted_scene

        prepared = prepare_for_undistortion(rec, files, folder, sizes)
        fp = fingerprint(model_files(model_dir), files, {"model_dir": str(model_dir.resolve()),
                                                         "image_folder": str(folder.resolve())})
        dest = und_dir if und_dir is not None else default_cache_dir(root, folder)
        und = undistorted_scene(prepared, folder, dest, fp, what=str(root))
        scene = read_colmap(und, downscale=resample, background=background, image_cache_mb=image_cache_mb,
                            images="images", test_every=test_every, undistort="never")
        if rec.num_points3D() and len(scene.points) != rec.num_points3D():  # pragma: no cover - pycolmap keeps them
            raise DatasetError(f"{und}: the undistorted model lost 3D points; delete {und} and load again")
        return scene

    views_all: list[tuple[Camera, Path]] = []
    for im in regs:
        c = rec.cameras[im.camera_id]
        path = files[im.name]
        w_disk, h_disk = sizes[im.name]
        sx, sy = w_disk / c.width, h_disk / c.height
        if abs(sx - sy) > 1.0 / min(w_disk, h_disk) + 1e-9:
            raise DatasetError(
                f"{path} is {w_disk}x{h_disk} but camera {im.camera_id} of the COLMAP model is {c.width}x{c.height} "
                f"(a different aspect ratio, so not a resized copy); use the images the model was made from"
            )
        pose = im.cam_from_world()
        try:
            cam = Camera(
                R=pose.rotation.matrix(),
                t=np.asarray(pose.translation, dtype=np.float64),
                fx=c.focal_length_x, fy=c.focal_length_y,
                cx=c.principal_point_x, cy=c.principal_point_y,
                width=c.width, height=c.height, background=background, image_name=im.name,
                meta={"colmap_image_id": int(im.image_id), "colmap_camera_id": int(im.camera_id)},
            )
        except ValueError as e:
            raise DatasetError(f"{model_dir}: image {im.name}: {e}") from None
        if (w_disk, h_disk) != (c.width, c.height):
            cam = cam.resized(w_disk, h_disk)
        if resample > 1:
            cam = cam.resized(max(1, round(w_disk / resample)), max(1, round(h_disk / resample)))
        views_all.append((cam, path))

    train, test = split_views(views_all, test_every, root)
    if rec.num_points3D() == 0:
        raise DatasetError(f"{model_dir} has no 3D points to initialise from; re-run SfM (triangulation failed)")
    pts = sorted(rec.points3D.items())  # by point id: a stable order across reads
    xyz = np.array([p.xyz for _, p in pts], dtype=np.float32)
    rgb = np.array([p.color for _, p in pts], dtype=np.float32) / 255.0
    if not np.all(np.isfinite(xyz)):
        raise DatasetError(f"{model_dir}: points3D contains NaN/inf coordinates")
    return SceneData(
        root=root,
        kind="colmap",
        train=train,
        test=test,
        points=xyz,
        colors=rgb,
        background=background,
        bounded=False,
        scene_extent=scene_extent([v.camera for v in train]),
        image_cache_mb=image_cache_mb,
    )
