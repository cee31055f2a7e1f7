"""Scene data shared by all readers, and :func:`load_dataset`, which detects the layout.

A :class:`SceneData` holds train/test :class:`View` s (camera + image file), the initial point
cloud, the background colour and the scene extent. Pixels are decoded lazily through a
byte-budgeted LRU cache (:mod:`dpges.data.images`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .camera import Camera
from .images import ImageCache, ImageReadError, composite, premultiply, read_rgba_uint8, resample_premultiplied

BACKGROUNDS: dict[str, tuple[float, float, float]] = {
    "white": (1.0, 1.0, 1.0),
    "black": (0.0, 0.0, 0.0),
    "gray": (0.5, 0.5, 0.5),
    "grey": (0.5, 0.5, 0.5),
}


class DatasetError(ValueError):
    """Bad dataset input. The message names the offending file and says how to fix it."""


@dataclass(eq=False)
class View:
    """One posed image: its camera (already scaled to the size the image is served at), the
    image file, and its index in the split."""

    camera: Camera
    image_path: Path
    index: int
    depth_path: Path | None = None
    """Optional (H, W) float32 ``.npy`` view-space depth (0 = empty), e.g. from ``dpges synth``."""
    normal_path: Path | None = None
    """Optional (H, W, 3) float32 ``.npy`` world-space unit normals."""
    mask_path: Path | None = None
    """Optional mask image (Nerfstudio ``mask_path``): 0 = not part of the scene. It multiplies the
    image's alpha, so masked pixels are trained (and scored) as the background colour."""

    @property
    def name(self) -> str:
        return self.camera.image_name or self.image_path.name


@dataclass(eq=False)
class SceneData:
    """A loaded scene. ``image(view)`` decodes on demand (cached within ``image_cache_mb``)."""

    root: Path
    kind: str
    """``"nerf_synthetic"`` or ``"colmap"``."""
    train: list[View]
    test: list[View]
    points: np.ndarray
    """(N, 3) float32 initial point positions."""
    colors: np.ndarray
    """(N, 3) float32 initial point colours in [0, 1]."""
    background: tuple[float, float, float]
    bounded: bool
    """True for object-centric synthetic scenes (NeRF-Synthetic); decides some loss weights."""
    scene_extent: float
    """3DGS ``getNerfppNorm`` radius: 1.1 x max distance of train camera centres from their mean."""
    image_cache_mb: float = 2048
    """Memory budget (MiB) of the decoded-image LRU cache (and a quarter of it again for the
    composited training images, see ``image``)."""
    _cache: ImageCache = field(init=False, repr=False)
    _rgb_cache: ImageCache = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._cache = ImageCache(int(self.image_cache_mb * 1024 * 1024))
        self._rgb_cache = ImageCache(int(self.image_cache_mb * 1024 * 1024) // 4)

    @property
    def cache(self) -> ImageCache:
        return self._cache

    def _premultiplied(self, view: View) -> np.ndarray:
        """(H, W, 4) float32 premultiplied RGBA at the camera's size."""
        cam = view.camera

        def load() -> np.ndarray:
            try:
                rgba = read_rgba_uint8(view.image_path)
                if view.mask_path is not None:
                    rgba = apply_mask(rgba, view.mask_path)
            except ImageReadError as e:
                raise DatasetError(str(e)) from None
            if rgba.shape[:2] == (cam.height, cam.width):
                return rgba  # cached as uint8: 4 bytes per pixel
            return resample_premultiplied(premultiply(rgba), cam.width, cam.height)

        arr = self._cache.get((str(view.image_path), str(view.mask_path), cam.width, cam.height), load)
        return premultiply(arr) if arr.dtype == np.uint8 else arr

    def image(self, view: View) -> torch.Tensor:
        """(H, W, 3) float32 in [0, 1]: ``rgb * a + background * (1 - a)``; a new tensor each call.

        The composited image is cached too (its own LRU, a quarter of ``image_cache_mb``): training
        asks for one every iteration, and converting and compositing a cached uint8 image took
        1.5-2.5 ms of a 50-60 ms iteration at 200x200 (``dpges bench train-profile``, "data")."""
        cam = view.camera
        key = (str(view.image_path), str(view.mask_path), cam.width, cam.height, tuple(self.background))
        rgb = self._rgb_cache.get(key, lambda: composite(self._premultiplied(view), self.background)[0].numpy())
        return torch.from_numpy(rgb.copy())  # a copy: a caller writing into it must not change the cache

    def alpha(self, view: View) -> torch.Tensor | None:
        """(H, W) float32 alpha, or None when the file has no alpha channel (all opaque)."""
        a = torch.from_numpy(np.ascontiguousarray(self._premultiplied(view)[..., 3]))
        return None if bool((a == 1.0).all()) else a

    def depth(self, view: View) -> torch.Tensor | None:
        """(H, W) float32 view-space depth (0 = empty) if the scene has depth maps, else None."""
        if view.depth_path is None:
            return None
        d = _load_npy(view.depth_path, 2)
        cam = view.camera
        if d.shape != (cam.height, cam.width):
            d = _resample_masked(d[..., None], d > 0, cam.width, cam.height)[..., 0]
        return torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32))

    def normal(self, view: View) -> torch.Tensor | None:
        """(H, W, 3) float32 world-space unit normals (0 = empty) if present, else None."""
        if view.normal_path is None:
            return None
        n = _load_npy(view.normal_path, 3)
        cam = view.camera
        if n.shape[:2] != (cam.height, cam.width):
            n = _resample_masked(n, np.linalg.norm(n, axis=-1) > 0, cam.width, cam.height)
            norm = np.linalg.norm(n, axis=-1, keepdims=True)
            n = np.where(norm > 0, n / np.maximum(norm, 1e-12), 0.0)
        return torch.from_numpy(np.ascontiguousarray(n, dtype=np.float32))

    @property
    def views(self) -> list[View]:
        return self.train + self.test

    def __repr__(self) -> str:
        return (
            f"SceneData(kind={self.kind!r}, root='{self.root}', train={len(self.train)}, test={len(self.test)}, "
            f"points={len(self.points)}, background={self.background}, bounded={self.bounded}, "
            f"scene_extent={self.scene_extent:.4f})"
        )


def apply_mask(rgba: np.ndarray, mask_path: Path) -> np.ndarray:
    """(H, W, 4) uint8 with alpha multiplied by the mask file (grey; any mode is converted).
    The mask must have the image's size."""
    m = read_rgba_uint8(mask_path)
    if m.shape[:2] != rgba.shape[:2]:
        raise DatasetError(f"mask {mask_path} is {m.shape[1]}x{m.shape[0]} but its image is "
                           f"{rgba.shape[1]}x{rgba.shape[0]}; masks must have the image's size")
    grey = m[..., :3].max(-1).astype(np.uint16)  # white = keep
    out = rgba.copy()
    out[..., 3] = (out[..., 3].astype(np.uint16) * grey // 255).astype(np.uint8)
    return out


def _load_npy(path: Path, ndim: int) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"map file not found: {path}") from None
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"cannot read {path}: {e}; re-create it (e.g. re-run `dpges synth`)") from None
    if a.ndim != ndim or not np.all(np.isfinite(a)):
        raise DatasetError(f"{path}: expected a finite {ndim}-D array, got shape {a.shape}")
    return a.astype(np.float32, copy=False)


def _resample_masked(x: np.ndarray, mask: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area-average (H, W, C) over valid pixels only; 0 where a new pixel has none."""
    m = mask.astype(np.float32)[..., None]
    num = resample_premultiplied(np.concatenate([x * m, m], -1).astype(np.float32), width, height)
    w = num[..., -1:]
    return np.where(w > 0, num[..., :-1] / np.maximum(w, 1e-12), 0.0).astype(np.float32)


def scene_extent(cameras: Sequence[Camera]) -> float:
    """3DGS ``getNerfppNorm``: ``1.1 * max_i |C_i - mean(C)|`` over camera centres ``C_i``.

    A single camera (or all at one spot) gives 0 there; we return 1.0 instead so that
    extent-scaled learning rates stay usable.
    """
    if not cameras:
        raise DatasetError("cannot compute the scene extent of an empty camera list")
    C = np.stack([c.center for c in cameras])
    r = 1.1 * float(np.max(np.linalg.norm(C - C.mean(0), axis=1)))
    return r if r > 0 else 1.0


def parse_background(background: str | Sequence[float] | None, default: str) -> tuple[float, float, float]:
    """``"white" | "black" | "gray"`` or 3 floats in [0, 1]; None means the dataset default."""
    if background is None:
        background = default
    if isinstance(background, str):
        key = background.strip().lower()
        if key not in BACKGROUNDS:
            raise DatasetError(f"unknown background {background!r}; use one of {sorted(BACKGROUNDS)} or 3 floats")
        return BACKGROUNDS[key]
    try:
        bg = tuple(float(v) for v in background)
    except (TypeError, ValueError):
        raise DatasetError(f"background must be a name or 3 floats, got {background!r}") from None
    if len(bg) != 3 or not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in bg):
        raise DatasetError(f"background must be 3 floats in [0, 1], got {background!r}")
    return bg  # type: ignore[return-value]


def split_views(views: Sequence[tuple[Camera, Path]], test_every: int, root: Path) -> tuple[list[View], list[View]]:
    """Train/test split of views sorted by name: every ``test_every``-th (index % n == 0) is a test
    view (3DGS/LLFF ``llffhold``); 0 puts every view in train. Raises when train would be empty."""
    if isinstance(test_every, bool) or not isinstance(test_every, (int, np.integer)) or test_every < 0:
        raise DatasetError(f"test_every must be an integer >= 0 (0 = no test split), got {test_every!r}")
    train: list[View] = []
    test: list[View] = []
    for k, (cam, path) in enumerate(views):
        split = test if test_every > 0 and k % test_every == 0 else train
        split.append(View(camera=cam, image_path=path, index=len(split)))
    if not train:
        raise DatasetError(f"{root}: the train split is empty ({len(views)} view(s), every {test_every}th is test); "
                           f"use --test-every 0 or add more images")
    return train, test


#: what each layout is recognised by, in the order they are tried (for the error message)
LAYOUTS = (
    ("nerf_synthetic", "transforms_train.json (NeRF-Synthetic / Blender)"),
    ("colmap", "sparse/0/ or sparse/ with cameras.bin|txt, images.bin|txt, points3D.bin|txt (COLMAP / 3DGS)"),
    ("llff", "poses_bounds.npy with images/ (LLFF)"),
    ("nerfstudio", "transforms.json (Nerfstudio / instant-ngp)"),
)


def _has_colmap_model(root: Path) -> bool:
    return any((d / f"cameras.{ext}").is_file() for d in (root / "sparse" / "0", root / "sparse") for ext in ("bin", "txt"))


def detect_layout(root: Path) -> str:
    """The scene layout of ``root``: ``"nerf_synthetic"``, ``"colmap"``, ``"llff"`` or
    ``"nerfstudio"`` (tried in that order, see :data:`LAYOUTS`); otherwise DatasetError naming
    what was looked for and what is there."""
    if not root.exists():
        raise DatasetError(f"dataset folder does not exist: {root}")
    if not root.is_dir():
        raise DatasetError(f"dataset path is not a folder: {root}; pass the scene folder")
    if (root / "transforms_train.json").exists():
        return "nerf_synthetic"
    if _has_colmap_model(root):
        return "colmap"
    if (root / "poses_bounds.npy").is_file():
        return "llff"
    if (root / "transforms.json").is_file():
        return "nerfstudio"
    if (root / "sparse").is_dir():
        return "colmap"  # an empty or broken sparse/: the COLMAP reader says what is missing
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())
    shown = ", ".join(entries[:20]) + (f", ... ({len(entries)} entries)" if len(entries) > 20 else "")
    hint = ""
    if any(root.glob("transforms_*.json")):
        hint = " It has transforms_*.json files but no transforms_train.json."
    elif (root / "images").is_dir():
        hint = f" It has images/ but no camera poses: run `dpges colmap {root / 'images'} OUT_DIR` first."
    looked = "; ".join(desc for _, desc in LAYOUTS)
    raise DatasetError(f"cannot tell the layout of {root}: looked for {looked}.{hint} Found: {shown or 'an empty folder'}")


def load_dataset(
    path: str | Path,
    *,
    downscale: int = 1,
    background: str | Sequence[float] | None = None,
    num_random_points: int = 100_000,
    seed: int = 0,
    image_cache_mb: float = 2048,
    images: str | None = None,
    test_every: int = 8,
    undistort: bool | str | Path = "auto",
    undistort_dir: str | Path | None = None,
    resolution: int = -1,
    quiet: bool = False,
) -> SceneData:
    """Load a NeRF-Synthetic, COLMAP, LLFF or Nerfstudio scene (layout auto-detected).

    Args:
        path: the scene folder.
        downscale: integer factor; images are served at ``round(W / downscale)``. COLMAP scenes
            use ``images_<downscale>/`` when it exists (and ``images`` is not given).
        background: ``"white"``, ``"black"``, ``"gray"`` or 3 floats; None = dataset default
            (white for NeRF-Synthetic, black for real captures).
        num_random_points: scenes without a point cloud (NeRF-Synthetic without ``points3d.ply``,
            LLFF, Nerfstudio without ``ply_file_path``): size of the random initial cloud.
        seed: seed of that random cloud.
        image_cache_mb: memory budget of the decoded-image LRU cache.
        images: image folder name inside the scene (e.g. ``"images_4"``; COLMAP and LLFF).
        test_every: real captures: every n-th image (sorted by name, index % n == 0) is a test
            view (3DGS/LLFF ``llffhold = 8``); 0 puts every image in train. NeRF-Synthetic has
            its own test split.
        undistort: distorted cameras: ``"auto"`` undistorts them into a cached copy
            (:mod:`dpges.data.undistort`), ``"never"`` raises. (True/False/a folder: older spellings.)
        undistort_dir: where the undistorted copy goes (default ``<scene>/undistorted``).
        resolution: 3DGS's ``-r``: 1, 2, 4 or 8 divide the image size (like ``downscale``);
            -1 (default) keeps it but caps images wider than 1600 px to 1600 px width; a value
            >= 16 is a target width (see :mod:`dpges.data.resolution`).
        quiet: no message when the 1.6k width cap applies.
    """
    from .resolution import apply_resolution, check_resolution

    root = Path(path).expanduser()
    if isinstance(downscale, bool) or not isinstance(downscale, (int, np.integer)) or downscale < 1:
        raise DatasetError(f"downscale must be an integer >= 1, got {downscale!r}")
    if image_cache_mb < 0:
        raise DatasetError(f"image_cache_mb must be >= 0, got {image_cache_mb}")
    check_resolution(resolution)
    if resolution in (2, 4, 8):  # a factor: the readers divide (and pick images_N folders)
        downscale, resolution = int(downscale) * int(resolution), 1
    kind = detect_layout(root)
    if kind == "nerf_synthetic":
        from .nerf_synthetic import read_nerf_synthetic

        if images is not None:
            raise DatasetError(f"{root} is a NeRF-Synthetic scene; --images is for COLMAP and LLFF scenes only")
        scene = read_nerf_synthetic(
            root,
            downscale=int(downscale),
            background=parse_background(background, "white"),
            num_random_points=num_random_points,
            seed=seed,
            image_cache_mb=image_cache_mb,
        )
    elif kind == "colmap":
        from .colmap_reader import read_colmap

        scene = read_colmap(
            root,
            downscale=int(downscale),
            background=parse_background(background, "black"),
            image_cache_mb=image_cache_mb,
            images=images,
            test_every=test_every,
            undistort=undistort,
            undistort_dir=undistort_dir,
        )
    elif kind == "llff":
        from .llff_reader import read_llff

        scene = read_llff(root, downscale=int(downscale), background=parse_background(background, "black"),
                          image_cache_mb=image_cache_mb, images=images, test_every=test_every,
                          num_random_points=num_random_points, seed=seed)
    else:
        from .nerfstudio_reader import read_nerfstudio

        if images is not None:
            raise DatasetError(f"{root} is a Nerfstudio scene (transforms.json names its image files); "
                               f"--images is for COLMAP and LLFF scenes only")
        scene = read_nerfstudio(root, downscale=int(downscale), background=parse_background(background, "black"),
                                image_cache_mb=image_cache_mb, test_every=test_every, undistort=undistort,
                                undistort_dir=undistort_dir, num_random_points=num_random_points, seed=seed)
    apply_resolution(scene, resolution, quiet=quiet)
    return scene
