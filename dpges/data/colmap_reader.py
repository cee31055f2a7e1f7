"""COLMAP scene reader: ``images/`` (or ``images_2/4/8``) + ``sparse/0`` (binary or text).

* The model is read with ``pycolmap.Reconstruction(path)``; registered images are sorted by
  name and every ``test_every``-th (index % n == 0) is a test view (3DGS/LLFF ``llffhold``).
* PINHOLE and SIMPLE_PINHOLE cameras are used as they are (COLMAP's pixel convention is ours:
  OpenCV axes, pixel centres at integer + 0.5). Distortion models with all distortion
  parameters zero count as pinhole. Others need undistortion (``pycolmap.undistort_images``),
  done on request into a separate folder.
* Intrinsics are scaled to the size of the image files actually on disk (``images_N``), then
  by ``1 / downscale`` when the images are resampled in memory.
* Initial points: ``points3D`` with their colours.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

# PIL must be loaded before pycolmap: pycolmap's module exports its own zlib symbols, and PIL
# loaded after it crashes (free(): invalid pointer) when writing PNGs.
import PIL.Image  # noqa: F401

from .camera import Camera
from .dataset import DatasetError, SceneData, View, scene_extent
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


def read_reconstruction(model_dir: Path) -> Any:
    pycolmap = import_pycolmap()
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with its C++ check text
        raise DatasetError(
            f"cannot read the COLMAP model in {model_dir}: {e}. The files may be truncated or from an "
            f"incompatible writer; re-export them (`colmap model_converter`) or re-run SfM."
        ) from None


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
            f"pass the right folder with images=... or copy the missing files."
        )
    return found


def undistorted_copy(root: Path, model_dir: Path, image_dir: Path, out: Path) -> Path:
    """Undistort the scene to PINHOLE with pycolmap into ``out`` (``out/images`` +
    ``out/sparse/0``) unless a complete copy is already there; returns ``out``."""
    if (out / "sparse" / "0").is_dir() and (out / "images").is_dir():
        return out
    pycolmap = import_pycolmap()
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir(parents=True)
        pycolmap.undistort_images(str(tmp), str(model_dir), str(image_dir), output_type="COLMAP")
    except Exception as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(f"undistorting {root} into {out} failed: {e}; pass undistort=<a writable folder>") from None
    flat = tmp / "sparse"
    (tmp / "sparse0").mkdir()
    for f in flat.iterdir():
        f.rename(tmp / "sparse0" / f.name)
    flat.rmdir()
    (tmp / "sparse").mkdir()
    (tmp / "sparse0").rename(tmp / "sparse" / "0")
    shutil.rmtree(tmp / "stereo", ignore_errors=True)
    for f in tmp.glob("run-colmap-*.sh"):
        f.unlink()
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)  # one rename: a crash leaves either no copy or a whole one
    return out


def _image_folder(root: Path, images: str | None, downscale: int) -> tuple[Path, int]:
    """The image folder and the remaining in-memory downscale factor."""
    if images is not None:
        folder = root / images
        if not folder.is_dir():
            raise DatasetError(f"image folder {folder} does not exist; images=... names a folder inside {root}")
        return folder, downscale
    if downscale > 1 and (root / f"images_{downscale}").is_dir():
        return root / f"images_{downscale}", 1
    folder = root / "images"
    if not folder.is_dir():
        others = sorted(p.name for p in root.glob("images*") if p.is_dir())
        raise DatasetError(f"COLMAP scene {root} has no images/ folder"
                           f"{'; found ' + ', '.join(others) + ' (pass images=NAME)' if others else ''}")
    return folder, downscale


def read_colmap(
    root: Path,
    *,
    downscale: int,
    background: tuple[float, float, float],
    image_cache_mb: float,
    images: str | None,
    test_every: int,
    undistort: bool | str | Path,
) -> SceneData:
    """Read a COLMAP scene folder; see the module docstring for the conventions."""
    if isinstance(test_every, bool) or not isinstance(test_every, (int, np.integer)) or test_every < 0:
        raise DatasetError(f"test_every must be an integer >= 0 (0 = no test split), got {test_every!r}")
    model_dir = find_sparse_model(root)
    rec = read_reconstruction(model_dir)
    folder, resample = _image_folder(root, images, downscale)

    distorted = sorted({c.model.name for c in rec.cameras.values() if not _is_effectively_pinhole(c)})
    if distorted:
        if not undistort:
            raise DatasetError(
                f"{model_dir} uses camera model(s) {', '.join(distorted)} with lens distortion, which dpges does "
                f"not model. Load with undistort=True (writes {root / 'undistorted'}), or run "
                f"pycolmap.undistort_images(OUT, '{model_dir}', '{root / 'images'}') and move OUT/sparse/* to "
                f"OUT/sparse/0. Supported as is: {', '.join(PINHOLE_MODELS)}."
            )
        if folder != root / "images":
            raise DatasetError(f"undistortion needs the full-resolution images/ folder the model was made from, "
                               f"not {folder.name}; drop images=... and use downscale instead")
        out = root / "undistorted" if undistort is True else Path(undistort)
        und = undistorted_copy(root, model_dir, folder, out)
        return read_colmap(und, downscale=downscale, background=background, image_cache_mb=image_cache_mb,
                           images=None, test_every=test_every, undistort=False)

    regs = [im for im in rec.images.values() if im.has_pose]
    if not regs:
        raise DatasetError(f"{model_dir} has no registered images (no poses); re-run SfM")
    regs.sort(key=lambda im: im.name)
    files = match_image_names([im.name for im in regs], folder)

    views_all: list[tuple[Camera, Path]] = []
    for im in regs:
        c = rec.cameras[im.camera_id]
        path = files[im.name]
        try:
            w_disk, h_disk = image_size(path)
        except ImageReadError as e:
            raise DatasetError(str(e)) from None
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

    train: list[View] = []
    test: list[View] = []
    for k, (cam, path) in enumerate(views_all):
        split = test if test_every > 0 and k % test_every == 0 else train
        split.append(View(camera=cam, image_path=path, index=len(split)))
    if not train:
        raise DatasetError(f"{root}: the train split is empty ({len(views_all)} registered image(s), every "
                           f"{test_every}th is test); use test_every=0 or register more images")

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
