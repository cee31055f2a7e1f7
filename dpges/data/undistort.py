"""Automatic undistortion of distorted COLMAP cameras into a cached, source-checked copy.

dpges renders pinhole cameras only (METHOD.md §14.1), so a scene whose cameras have lens
distortion (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV, the fisheye models ...) is resampled
once to PINHOLE with COLMAP's own undistorter (``pycolmap.undistort_images``) and the copy is
read instead. The copy is a plain COLMAP scene (``images/`` + ``sparse/0``) plus
``source.json``:

* **Cached**: the next load reuses it.
* **Checked**: ``source.json`` holds a fingerprint of the source (SHA-256 of the model files, the
  image folder, and name / size / modification time of every registered image). A copy made
  from another model or other images is redone, never silently reused.
* **Atomic**: built in a hidden ``.NAME.partial-PID`` folder next to the destination and moved
  into place by rename, so a crash leaves the old copy or none, never half of one.

Cameras whose model size differs from the image files (a model made on full-size photos, with
downscaled copies on disk) are rescaled to the file size first (``pycolmap.Camera.rescale``),
so that undistortion works on ``images_N`` folders too.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

from .dataset import DatasetError

#: bump when the undistorted copy's format or the recipe changes (old copies are then redone)
CACHE_VERSION = 1
MODEL_FILES = ("cameras", "images", "points3D", "rigs", "frames")


def default_cache_dir(root: Path, image_folder: Path) -> Path:
    """``SCENE/undistorted`` for ``images/``, ``SCENE/undistorted_<folder>`` for others."""
    name = "undistorted" if image_folder.name == "images" else f"undistorted_{image_folder.name}"
    return root / name


def fingerprint(model_files: list[Path], images: dict[str, Path], extra: dict | None = None) -> dict:
    """What the copy was made from: file hashes of the model, and name/size/mtime of the images."""
    h = {}
    for p in sorted(model_files):
        d = hashlib.sha256()
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                d.update(chunk)
        h[p.name] = d.hexdigest()
    imgs = hashlib.sha256()
    for name in sorted(images):
        st = images[name].stat()
        imgs.update(f"{name}\0{images[name].name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return {"version": CACHE_VERSION, "model": h, "images": imgs.hexdigest(), "num_images": len(images),
            **(extra or {})}


def model_files(model_dir: Path) -> list[Path]:
    """The model's files (``cameras.bin`` ... or ``.txt``) that exist."""
    return [model_dir / f"{n}.{ext}" for n in MODEL_FILES for ext in ("bin", "txt") if (model_dir / f"{n}.{ext}").is_file()]


def _cache_valid(dest: Path, fp: dict) -> bool:
    try:
        saved = json.loads((dest / "source.json").read_text())
    except (OSError, ValueError):
        return False
    return saved == fp and (dest / "sparse" / "0").is_dir() and (dest / "images").is_dir()


def prepare_for_undistortion(rec: Any, files: dict[str, Path], folder: Path, sizes: dict[str, tuple[int, int]]) -> Any:
    """A copy of ``rec`` whose image names are the files' paths relative to ``folder`` (the reader
    matches names loosely, pycolmap needs them exact) and whose cameras have the files' size.

    Raises DatasetError when one camera's images have different sizes on disk."""
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    by_cam: dict[int, tuple[int, int, str]] = {}
    for im in out.images.values():
        if not im.has_pose:
            continue
        path = files[im.name]
        size = sizes[im.name]
        prev = by_cam.get(im.camera_id)
        if prev is not None and prev[:2] != size:
            raise DatasetError(
                f"{path} is {size[0]}x{size[1]} but {prev[2]} of the same COLMAP camera {im.camera_id} is "
                f"{prev[0]}x{prev[1]}; one camera's images must share a size (re-run SfM with one camera per image)")
        by_cam[im.camera_id] = (*size, str(path))
        im.name = path.relative_to(folder).as_posix()
    for cid, (w, h, _) in by_cam.items():
        cam = out.cameras[cid]
        if (cam.width, cam.height) != (w, h):
            cam.rescale(w, h)
    return out


def undistorted_scene(rec: Any, folder: Path, dest: Path, fp: dict, *, what: str, num_threads: int = -1) -> Path:
    """The undistorted copy of ``rec`` (images in ``folder``) at ``dest``: reused when its
    ``source.json`` equals ``fp``, else (re)made atomically. Prints one line saying which.

    ``rec`` must already be prepared (:func:`prepare_for_undistortion`). Returns ``dest``."""
    import pycolmap

    dest = Path(dest).expanduser()
    if _cache_valid(dest, fp):
        print(f"dpges: {what}: using the undistorted copy in {dest}", file=sys.stderr)
        return dest
    if dest.exists() and not (dest / "source.json").is_file() and any(dest.iterdir()):
        raise DatasetError(f"{dest} exists and is not a dpges undistorted copy (no source.json); "
                           f"pass --undistort-dir to an empty or new folder")
    redo = dest.exists()
    n = sum(1 for im in rec.images.values() if im.has_pose)
    models = sorted({c.model.name for c in rec.cameras.values()})
    print(f"dpges: {what}: undistorting {n} image(s) ({', '.join(models)} -> PINHOLE) into {dest}"
          f"{' (the source changed since the last copy)' if redo else ''}", file=sys.stderr)
    tmp = dest.parent / f".{dest.name}.partial-{os.getpid()}"
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "input").mkdir(parents=True)
        rec.write(str(tmp / "input"))
        old_level = pycolmap.logging.minloglevel
        pycolmap.logging.minloglevel = 1  # COLMAP's INFO log is one line per image; keep warnings
        try:
            pycolmap.undistort_images(str(tmp), str(tmp / "input"), str(folder), output_type="COLMAP",
                                      num_threads=num_threads)
        finally:
            pycolmap.logging.minloglevel = old_level
        (tmp / "sparse0").mkdir()
        for f in (tmp / "sparse").iterdir():
            f.rename(tmp / "sparse0" / f.name)
        (tmp / "sparse").rmdir()
        (tmp / "sparse").mkdir()
        (tmp / "sparse0").rename(tmp / "sparse" / "0")
        for junk in ("input", "stereo"):
            shutil.rmtree(tmp / junk, ignore_errors=True)
        for f in tmp.glob("run-colmap-*.sh"):
            f.unlink()
        done = sum(1 for _ in (tmp / "images").rglob("*") if _.is_file())
        if done != n:
            raise DatasetError(f"pycolmap wrote {done} of {n} undistorted images (see its log above)")
        (tmp / "source.json").write_text(json.dumps(fp, indent=2, sort_keys=True) + "\n")
    except DatasetError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except (OSError, ValueError, RuntimeError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(f"{what}: undistorting into {dest} failed: {e}; pass --undistort-dir FOLDER "
                           f"(a writable folder) or undistort the scene yourself") from None
    old = dest.parent / f".{dest.name}.old-{os.getpid()}"
    if dest.exists():
        dest.rename(old)  # two renames: a crash in between leaves no copy (redone next time), never a torn one
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    return dest
