"""The dataset options a run is trained with, shared by ``dpges train``, ``eval`` and ``render``.

``dpges train`` saves them in ``OUT/config.json``; eval and render of the run load the dataset
with the same options (their own ``--images``, ``--resolution`` ... override the saved ones), so
the test views they score are the views the run held out, at the size it trained on.
"""

from __future__ import annotations

from typing import Any, Mapping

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
