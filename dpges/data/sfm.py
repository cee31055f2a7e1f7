"""``dpges colmap IMAGES_DIR OUT_DIR``: structure from motion on a folder of photos.

Pipeline (pycolmap, COLMAP's own library, all on the CPU):

1. SIFT features (``pycolmap.extract_features``), images imported first so that a single shared
   camera is used when ``single_camera`` is set; extracted in batches to show progress.
2. Matching: exhaustive for <= 50 images, sequential (neighbours by file name, as for video
   frames) above that; ``matcher`` overrides.
3. Incremental mapping (``pycolmap.incremental_mapping``); the largest model is kept.
4. Undistortion to PINHOLE (``pycolmap.undistort_images``).

Output: ``OUT_DIR/images`` + ``OUT_DIR/sparse/0`` (undistorted, PINHOLE), which
:func:`dpges.data.load_dataset` reads; ``OUT_DIR/distorted`` keeps the database and the model
before undistortion (as 3DGS's ``convert.py`` does).
"""

from __future__ import annotations

import contextlib
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Literal

from .colmap_reader import import_pycolmap  # imports PIL before pycolmap (zlib clash)
from .images import IMAGE_EXTENSIONS, ImageReadError, image_size

EXHAUSTIVE_MAX_IMAGES = 50


class SfmError(ValueError):
    """Bad input to ``dpges colmap`` or a failed reconstruction; the message says what to do."""


@dataclass
class ColmapConfig:
    """Structure from motion on a folder of photos with pycolmap (CPU SIFT, matching, incremental
    mapping, undistortion to PINHOLE). Writes OUT_DIR/images + OUT_DIR/sparse/0, a COLMAP scene
    that `dpges train` reads."""

    images_dir: Path = field(metadata={"exists": True})
    """Folder of input photos (.jpg/.png/...; sub-folders are included, names keep their path)."""
    out_dir: Path
    """Output scene folder (created): images/ (undistorted), sparse/0/, distorted/ (database, raw model)."""
    matcher: Literal["auto", "exhaustive", "sequential"] = "auto"
    """Image pairs to match: all pairs (exhaustive), neighbours in file-name order (sequential,
    for video frames), or auto = exhaustive up to 50 images, else sequential."""
    camera_model: Literal["SIMPLE_RADIAL", "PINHOLE", "SIMPLE_PINHOLE", "RADIAL", "OPENCV"] = "SIMPLE_RADIAL"
    """COLMAP camera model to estimate; distortion is removed at the end either way."""
    single_camera: bool = True
    """All photos share one camera (same lens and zoom); turn off for mixed sources."""
    max_image_size: int = field(default=3200, metadata={"min": 64, "max": 100_000})
    """Photos larger than this (longest side, pixels) are downscaled for feature extraction only."""
    num_threads: int = field(default=-1, metadata={"min": -1})
    """CPU threads for extraction, matching, mapping and undistortion (-1 = all cores)."""
    seed: int = field(default=0, metadata={"min": 0, "max": 2**31 - 1})
    """Seed of COLMAP's random number generator (RANSAC, initial pair), for repeatable runs."""
    overwrite: bool = False
    """Replace an existing OUT_DIR/images and sparse/ (distorted/ is scratch space, always rewritten)."""
    verbose: bool = False
    """Show COLMAP's own log instead of the progress bars."""


@dataclass
class SfmResult:
    """What :func:`reconstruct` produced."""

    out_dir: Path
    num_images: int
    num_registered: int
    num_points: int
    mean_reprojection_error: float
    """Pixels, from bundle adjustment of the (distorted) model."""
    mean_track_length: float
    unregistered: list[str] = field(default_factory=list)
    matcher: str = ""
    seconds: dict[str, float] = field(default_factory=dict)

    def summary(self) -> str:
        lines = [
            f"registered {self.num_registered}/{self.num_images} images, {self.num_points} points, "
            f"mean reprojection error {self.mean_reprojection_error:.3f} px, "
            f"mean track length {self.mean_track_length:.2f} ({self.matcher} matching)",
            "time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items()),
            f"wrote {self.out_dir}/images and {self.out_dir}/sparse/0 (PINHOLE)",
        ]
        if self.unregistered:
            shown = ", ".join(self.unregistered[:10]) + (" ..." if len(self.unregistered) > 10 else "")
            lines.append(f"not registered ({len(self.unregistered)}): {shown}")
        return "\n".join(lines)


def list_photos(images_dir: Path) -> list[str]:
    """Image names (posix paths relative to ``images_dir``), sorted."""
    names = []
    for p in images_dir.rglob("*"):
        rel = p.relative_to(images_dir)
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not any(s.startswith(".") for s in rel.parts):
            names.append(rel.as_posix())
    return sorted(names)


def _check_config(cfg: ColmapConfig) -> tuple[Path, Path, list[str]]:
    images_dir = Path(cfg.images_dir).expanduser().resolve()
    out_dir = Path(cfg.out_dir).expanduser().resolve()
    if not images_dir.is_dir():
        raise SfmError(f"images folder does not exist: {cfg.images_dir}")
    if out_dir == images_dir or out_dir.is_relative_to(images_dir) or images_dir.is_relative_to(out_dir / "images"):
        raise SfmError(f"OUT_DIR ({out_dir}) must not be inside IMAGES_DIR ({images_dir}) or the other way round; "
                       f"pick a separate output folder")
    if cfg.matcher not in ("auto", "exhaustive", "sequential"):
        raise SfmError(f"matcher must be auto, exhaustive or sequential, got {cfg.matcher!r}")
    if not (cfg.max_image_size == -1 or cfg.max_image_size >= 64):
        raise SfmError(f"max_image_size must be >= 64 pixels (or -1 for no limit), got {cfg.max_image_size}")
    if cfg.num_threads == 0 or cfg.num_threads < -1:
        raise SfmError(f"num_threads must be -1 (all cores) or >= 1, got {cfg.num_threads}")
    names = list_photos(images_dir)
    if len(names) < 2:
        raise SfmError(f"{images_dir} holds {len(names)} image(s) ({', '.join(IMAGE_EXTENSIONS)}); "
                       f"structure from motion needs at least 2 overlapping photos (20+ for a good model)")
    if cfg.single_camera:
        sizes: dict[tuple[int, int], list[str]] = {}
        for n in names:
            try:
                sizes.setdefault(image_size(images_dir / n), []).append(n)
            except ImageReadError as e:
                raise SfmError(str(e)) from None
        if len(sizes) > 1:
            desc = "; ".join(f"{w}x{h}: {len(v)} (e.g. {v[0]})" for (w, h), v in sorted(sizes.items()))
            raise SfmError(f"photos in {images_dir} have different sizes ({desc}), so they cannot share one "
                           f"camera; pass --no-single-camera, or resize them to one size")
    if any((out_dir / n).exists() for n in ("images", "sparse")) and not cfg.overwrite:
        raise SfmError(f"{out_dir} already holds a scene (images/ or sparse/); "
                       f"pass --overwrite to replace it or choose another OUT_DIR")
    return images_dir, out_dir, names


@contextlib.contextmanager
def _colmap_log(pycolmap: Any, verbose: bool) -> Iterator[None]:
    """Silence COLMAP's INFO log (glog) unless verbose; warnings and errors still show."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = old if verbose else 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


@contextlib.contextmanager
def _stage_errors() -> Iterator[None]:
    """pycolmap reports failed checks as ValueError/RuntimeError with C++ text: say so plainly."""
    try:
        yield
    except SfmError:
        raise
    except (ValueError, RuntimeError, OSError) as e:
        raise SfmError(f"COLMAP failed: {e}. Rerun with --verbose to see COLMAP's log.") from None


class _Progress:
    """tqdm bars per stage on stderr; off when verbose, so that they do not fight glog's output."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled

    def bar(self, desc: str, total: int | None, unit: str) -> Any:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, disable=not self.enabled, dynamic_ncols=True,
                    file=sys.stderr, leave=True)


def _extract(pycolmap: Any, cfg: ColmapConfig, db: Path, images_dir: Path, names: list[str], prog: _Progress) -> None:
    mode = pycolmap.CameraMode.SINGLE if cfg.single_camera else pycolmap.CameraMode.AUTO
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    # Import all images first: with SINGLE the camera is created once here, and the batched
    # extraction below reuses the database's images (and their camera) instead of new ones.
    pycolmap.Database.open(str(db)).close()  # creates the empty database file
    pycolmap.import_images(str(db), str(images_dir), camera_mode=mode, image_names=names, options=reader)
    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = cfg.max_image_size
    ext.num_threads = cfg.num_threads
    batch = 8
    with prog.bar("features (SIFT)", len(names), "img") as bar:
        for i in range(0, len(names), batch):
            chunk = names[i:i + batch]
            pycolmap.extract_features(str(db), str(images_dir), image_names=chunk, camera_mode=mode,
                                      reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
            bar.update(len(chunk))


def choose_matcher(matcher: str, num_images: int) -> str:
    """``auto`` -> exhaustive for <= 50 images (all pairs are affordable), else sequential."""
    if matcher == "auto":
        return "exhaustive" if num_images <= EXHAUSTIVE_MAX_IMAGES else "sequential"
    return matcher


def _match(pycolmap: Any, cfg: ColmapConfig, db: Path, n: int, prog: _Progress) -> str:
    kind = choose_matcher(cfg.matcher, n)
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = cfg.num_threads
    pairs = n * (n - 1) // 2 if kind == "exhaustive" else None
    with prog.bar(f"matching ({kind}{f', {pairs} pairs' if pairs else ''})", 1, "stage") as bar:
        if kind == "exhaustive":
            pycolmap.match_exhaustive(str(db), matching_options=opts, device=pycolmap.Device.cpu)
        else:
            pycolmap.match_sequential(str(db), matching_options=opts, device=pycolmap.Device.cpu)
        bar.update(1)
    return kind


def _map(pycolmap: Any, cfg: ColmapConfig, db: Path, images_dir: Path, sparse: Path, n: int,
         prog: _Progress) -> tuple[dict[int, Any], Any]:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.num_threads
    opts.random_seed = cfg.seed
    # COLMAP drops models under 10 images; small photo sets would then give nothing.
    opts.min_model_size = max(2, min(opts.min_model_size, n // 2))
    with prog.bar("mapping (incremental)", n, "img") as bar:

        def step(k: int) -> None:  # callbacks: initial pair (2 images), then one image each
            bar.update(max(0, min(k, n - bar.n)))

        models = pycolmap.incremental_mapping(str(db), str(images_dir), str(sparse), options=opts,
                                              initial_image_pair_callback=lambda: step(2),
                                              next_image_callback=lambda: step(1))
        best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), default=None)
        if best is not None:  # show the kept model's count (other models' images were counted too)
            bar.n = best.num_reg_images()
            bar.refresh()
    return models, best


def _install(tmp: Path, out_dir: Path) -> None:
    """Move an undistortion result (tmp/images, tmp/sparse/*) to out_dir/images, out_dir/sparse/0."""
    for name in ("images", "sparse"):
        shutil.rmtree(out_dir / name, ignore_errors=True)
    (tmp / "images").rename(out_dir / "images")
    (out_dir / "sparse").mkdir()
    (tmp / "sparse").rename(out_dir / "sparse" / "0")
    shutil.rmtree(tmp, ignore_errors=True)


def reconstruct(cfg: ColmapConfig) -> SfmResult:
    """Run the whole pipeline; raises :class:`SfmError` on bad input or when nothing registers."""
    images_dir, out_dir, names = _check_config(cfg)
    pycolmap = import_pycolmap()
    prog = _Progress(enabled=not cfg.verbose)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in ("images", "sparse", "distorted", ".undistort_tmp"):
        shutil.rmtree(out_dir / name, ignore_errors=True)
    work = out_dir / "distorted"
    (work / "sparse").mkdir(parents=True)
    db = work / "database.db"
    seconds: dict[str, float] = {}
    pycolmap.set_random_seed(cfg.seed)
    with _colmap_log(pycolmap, cfg.verbose), _stage_errors():
        t = time.perf_counter()
        _extract(pycolmap, cfg, db, images_dir, names, prog)
        seconds["features"] = time.perf_counter() - t

        t = time.perf_counter()
        matcher = _match(pycolmap, cfg, db, len(names), prog)
        seconds["matching"] = time.perf_counter() - t

        t = time.perf_counter()
        models, best = _map(pycolmap, cfg, db, images_dir, work / "sparse", len(names), prog)
        seconds["mapping"] = time.perf_counter() - t
        if best is None or best.num_reg_images() < 2:
            raise SfmError(
                f"no reconstruction: COLMAP could not register two views of {images_dir} (too little texture "
                f"or overlap?). Use more photos with ~60% overlap, avoid blank walls, or try --matcher exhaustive."
            )
        # Keep only the chosen model as distorted/sparse/0 (incremental_mapping wrote 0, 1, ...).
        for sub in (work / "sparse").iterdir():
            shutil.rmtree(sub)
        model_dir = work / "sparse" / "0"
        model_dir.mkdir()
        best.write(str(model_dir))

        t = time.perf_counter()
        tmp = out_dir / ".undistort_tmp"
        with prog.bar("undistorting", 1, "stage") as bar:
            pycolmap.undistort_images(str(tmp), str(model_dir), str(images_dir), output_type="COLMAP",
                                      num_threads=cfg.num_threads)
            bar.update(1)
        _install(tmp, out_dir)
        seconds["undistortion"] = time.perf_counter() - t

    registered = {im.name for im in best.images.values() if im.has_pose}
    return SfmResult(
        out_dir=out_dir,
        num_images=len(names),
        num_registered=len(registered),
        num_points=best.num_points3D(),
        mean_reprojection_error=float(best.compute_mean_reprojection_error()),
        mean_track_length=float(best.compute_mean_track_length()),
        unregistered=[n for n in names if n not in registered],
        matcher=matcher,
        seconds=seconds,
    )


def run_colmap(cfg: ColmapConfig) -> int:
    """CLI entry: reconstruct and print the summary. Returns 0, or 2 after printing an error."""
    try:
        res = reconstruct(cfg)
    except SfmError as e:
        print(f"dpges colmap: error: {e}", file=sys.stderr)
        return 2
    print(res.summary())
    if res.num_registered < res.num_images:
        print(f"warning: {res.num_images - res.num_registered} image(s) were not registered and are not in "
              f"the scene", file=sys.stderr)
    return 0
