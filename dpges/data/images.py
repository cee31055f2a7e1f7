"""Image files: header reads, decoding, resampling, and a byte-budgeted LRU cache.

Images are decoded on first use and kept in an LRU cache whose size is counted in bytes, so a
300-image 800x800 scene never needs more memory than the budget (the rest are decoded again
when asked for). Full-resolution images are cached as the file's own uint8 RGBA (4 bytes per
pixel: 300 x 800 x 800 x 4 = 768 MB), resampled ones as float32 premultiplied RGBA.

Compositing is ``rgb * a + background * (1 - a)`` on straight (non-premultiplied) alpha, which
is what NeRF-Synthetic PNGs store. Resampling averages *premultiplied* colour and alpha, so that
downscaling then compositing equals compositing then downscaling (no dark or light fringes).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


class ImageReadError(OSError):
    """An image file is missing, unreadable, or not an image. The message names the file."""


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from the file header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except FileNotFoundError:
        raise ImageReadError(f"image file not found: {path}") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise ImageReadError(f"cannot read image {path}: {e}; is it a valid image file?") from None


def read_rgba_uint8(path: Path) -> np.ndarray:
    """Decode an image to (H, W, 4) uint8 straight RGBA (opaque alpha when the file has none).

    Grey, palette and 16-bit files are converted by PIL; 16-bit values are reduced to 8 bits.
    """
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                arr = np.asarray(im, dtype=np.float64)
                arr = np.clip(arr / 257.0 + 0.5, 0, 255).astype(np.uint8)
                im = Image.fromarray(arr, mode="L")
            rgba = np.asarray(im.convert("RGBA"), dtype=np.uint8)
    except FileNotFoundError:
        raise ImageReadError(f"image file not found: {path}") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise ImageReadError(f"cannot decode image {path}: {e}; the file may be truncated or corrupt") from None
    return rgba


def premultiply(rgba_u8: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8 straight RGBA -> (H, W, 4) float32 ``[rgb * a, a]`` in [0, 1]."""
    f = rgba_u8.astype(np.float32) * (1.0 / 255.0)
    f[..., :3] *= f[..., 3:4]
    return f


def resample_premultiplied(pm: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area-average resample of premultiplied RGBA (H, W, 4) float32 to (height, width, 4).

    Area averaging (``torch`` adaptive average pooling) is the exact box filter for integer
    factors and a close one otherwise; it is what a sensor with bigger pixels would record.
    """
    if pm.shape[0] == height and pm.shape[1] == width:
        return pm
    x = torch.from_numpy(np.ascontiguousarray(pm)).permute(2, 0, 1)[None]
    y = torch.nn.functional.interpolate(x, size=(height, width), mode="area")
    return y[0].permute(1, 2, 0).contiguous().numpy()


def composite(pm: np.ndarray, background: tuple[float, float, float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Premultiplied (H, W, 4) -> ``(rgb (H, W, 3) float32 = rgb_pm + bg (1 - a), alpha (H, W))``."""
    a = pm[..., 3]
    rgb = pm[..., :3] + np.asarray(background, dtype=np.float32) * (1.0 - a)[..., None]
    np.clip(rgb, 0.0, 1.0, out=rgb)
    return torch.from_numpy(rgb), torch.from_numpy(np.ascontiguousarray(a))


class ImageCache:
    """Thread-safe LRU cache of decoded images, bounded in bytes.

    ``get(key, loader)`` returns the cached array or calls ``loader()`` and stores its result.
    An item bigger than the whole budget is returned but not stored.
    """

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"image cache budget must be >= 0 bytes, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[object, np.ndarray] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    @property
    def nbytes(self) -> int:
        """Bytes currently held."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: object, loader: Callable[[], np.ndarray]) -> np.ndarray:
        with self._lock:
            arr = self._items.get(key)
            if arr is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return arr
            self.misses += 1
        # Decode outside the lock so that several threads can decode at once.
        arr = loader()
        size = int(arr.nbytes)
        with self._lock:
            if key in self._items or size > self.max_bytes:
                return arr
            self._items[key] = arr
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, old = self._items.popitem(last=False)
                self._bytes -= int(old.nbytes)
        return arr

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0


def list_images(folder: Path) -> list[Path]:
    """Image files directly inside ``folder`` (by extension, case-insensitive), sorted by name."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def write_png_atomic(path: Path, rgb_or_rgba: np.ndarray) -> None:
    """Write a uint8 (H, W, 3|4) array as PNG through a temp file + ``os.replace``."""
    from dpges.atomic import atomic_open

    with atomic_open(path) as f:
        Image.fromarray(np.ascontiguousarray(rgb_or_rgba)).save(f, format="PNG")
