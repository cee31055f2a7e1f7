"""The dataset options a run is trained with, shared by ``dpges train``, ``eval`` and ``render``.

``dpges train`` saves them in ``OUT/config.json``; eval and render of the run load the dataset
with the same options (their own ``--images``, ``--resolution`` ... override the saved ones), so
the test views they score are the views the run held out, at the size it trained on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Optional

#: load_dataset keyword -> default when a (older) config.json does not have it
READER_DEFAULTS: dict[str, Any] = {
    "downscale": 1,
    "background": None,
    "images": None,
    "resolution": -1,
    "test_every": 8,
    "undistort": "auto",
    "undistort_dir": None,
}


def reader_options(saved: Any, overrides: Any = None) -> dict[str, Any]:
    """``load_dataset`` keywords from a config (a dataclass or a config.json dict), each replaced
    by ``overrides``' value where that is not None."""

    def get(src: Any, key: str) -> Any:
        if src is None:
            return None
        return src.get(key) if isinstance(src, Mapping) else getattr(src, key, None)

    out = {}
    for key, default in READER_DEFAULTS.items():
        v = get(overrides, key)
        if v is None:
            v = get(saved, key)
        out[key] = default if v is None else v
    out["downscale"] = int(out["downscale"])
    return out


@dataclass(kw_only=True)
class ReaderOverrides:
    """The reader options of ``dpges eval`` and ``dpges render``: None keeps the run's value
    (keyword-only, so configs with positional fields can inherit them)."""

    images: Optional[str] = None
    """Image folder inside the scene, e.g. images_4 (default: the run's, from its config.json)."""
    resolution: Optional[int] = field(default=None, metadata={"min": -1})
    """As 3DGS's -r: 1, 2, 4, 8, a target width >= 16, or -1 (default: the run's)."""
    test_every: Optional[int] = field(default=None, metadata={"min": 0})
    """Every N-th image is a test view (default: the run's; 8 when unknown)."""
    background: Optional[str] = None
    """Background colour: white, black or gray (default: the run's)."""
    undistort: Optional[Literal["auto", "never"]] = None
    """Distorted cameras: auto (undistorted copy) or never (default: the run's)."""
    undistort_dir: Optional[Path] = None
    """Folder of the undistorted copy (default: the run's)."""
