"""``--resolution``: the image size training and evaluation use, as 3DGS's ``-r`` option.

* ``1, 2, 4, 8``: divide width and height by that factor (``round(W / r)``; the readers do it,
  and COLMAP/LLFF scenes read ``images_r/`` when it exists).
* ``-1`` (default): the files' size, except that images wider than 1600 px are scaled to 1600 px
  width (3DGS does the same, to bound memory and time), with a message.
* ``>= 16``: a target width in pixels; the height keeps the aspect ratio. Each image is scaled
  by ``r / W`` on its own (3DGS's rule), so portrait and landscape photos of one capture both
  get width ``r``. We round ``H r / W`` where 3DGS truncates. Upscaling is refused.

Resizing a view only changes its camera (:meth:`Camera.resized`, an exact per-axis scale of the
intrinsics); the image is area-averaged to the camera's size when it is decoded.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from .dataset import DatasetError

if TYPE_CHECKING:
    from .dataset import SceneData

#: 3DGS's default width cap (``-r -1``)
MAX_WIDTH = 1600
FACTORS = (1, 2, 4, 8)
MIN_TARGET_WIDTH = 16


def check_resolution(resolution: int) -> None:
    """Raise DatasetError unless ``resolution`` is -1, 1, 2, 4, 8 or a width >= 16."""
    ok = (isinstance(resolution, int) and not isinstance(resolution, bool)
          and (resolution == -1 or resolution in FACTORS or resolution >= MIN_TARGET_WIDTH))
    if not ok:
        raise DatasetError(f"--resolution {resolution!r}: use 1, 2, 4 or 8 (divide the image size), a target width "
                           f">= {MIN_TARGET_WIDTH} pixels, or -1 (full size, capped to {MAX_WIDTH} px width)")


def target_size(width: int, height: int, resolution: int) -> tuple[int, int]:
    """The served size of a ``width x height`` image under ``resolution`` (-1 or a target width;
    factors are applied by the readers)."""
    if resolution in FACTORS:
        return max(1, round(width / resolution)), max(1, round(height / resolution))
    target = MAX_WIDTH if resolution == -1 else resolution
    if resolution == -1 and width <= MAX_WIDTH:
        return width, height
    return target, max(1, round(height * target / width))


def apply_resolution(scene: "SceneData", resolution: int, *, quiet: bool = False) -> None:
    """Resize the cameras of ``scene`` in place for ``resolution`` -1 or a target width."""
    if resolution in FACTORS:
        return
    capped = 0
    for view in scene.views:
        cam = view.camera
        w, h = target_size(cam.width, cam.height, resolution)
        if (w, h) == (cam.width, cam.height):
            continue
        if w > cam.width:
            raise DatasetError(f"--resolution {resolution}: {view.image_path} is only {cam.width} px wide; "
                               f"choose a width <= {cam.width} or -1 for the full size (upscaling adds no detail)")
        view.camera = cam.resized(w, h)
        capped += 1
    if resolution == -1 and capped and not quiet:
        print(f"dpges: {capped} image(s) of {scene.root} are wider than {MAX_WIDTH} px and are used at {MAX_WIDTH} px "
              f"width (as 3DGS does); --resolution 1 keeps the full size", file=sys.stderr)
