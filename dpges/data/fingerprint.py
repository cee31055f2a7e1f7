"""A dataset's fingerprint: what ``dpges train --resume`` checks so that a run never continues
on other images than it started with.

The fingerprint holds the layout, the view counts, the image names, their pixel sizes and file
sizes, and a SHA-256 of every camera (pose and intrinsics, rounded to 1e-6) — cheap to compute
(no image is decoded) and different for any other scene, a re-split, another downscale or a
moved camera.  It is saved as ``OUT/dataset.json`` when a run starts.
"""

from __future__ import annotations

import hashlib

import numpy as np

from .dataset import SceneData


def _camera_bytes(cam) -> bytes:
    vals = np.concatenate([np.asarray(cam.R, np.float64).ravel(), np.asarray(cam.t, np.float64).ravel(),
                           [cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height]])
    return np.round(vals, 6).astype("<f8").tobytes()


def dataset_fingerprint(data: SceneData) -> dict:
    """JSON-ready fingerprint of a loaded scene (module doc)."""
    h = hashlib.sha256()
    splits = {}
    for split in ("train", "test"):
        views = getattr(data, split)
        names = []
        for v in views:
            h.update(split.encode() + v.name.encode() + _camera_bytes(v.camera))
            try:
                nbytes = v.image_path.stat().st_size
            except OSError:
                nbytes = -1
            h.update(str(nbytes).encode())
            names.append(v.name)
        splits[split] = {"count": len(views), "names": names,
                         "sizes": sorted({f"{v.camera.width}x{v.camera.height}" for v in views})}
    return {"kind": data.kind, "train": splits["train"], "test": splits["test"], "cameras_sha256": h.hexdigest()}


def fingerprint_differences(saved: dict, now: dict) -> list[str]:
    """Human-readable differences between two fingerprints ([] when they match)."""
    out = []
    if saved.get("kind") != now.get("kind"):
        out.append(f"layout {saved.get('kind')} -> {now.get('kind')}")
    for split in ("train", "test"):
        a, b = saved.get(split, {}), now.get(split, {})
        if a.get("count") != b.get("count"):
            out.append(f"{a.get('count')} -> {b.get('count')} {split} views")
        elif a.get("names") != b.get("names"):
            changed = [x for x, y in zip(a.get("names", []), b.get("names", [])) if x != y]
            out.append(f"{split} image names differ (first: {changed[0] if changed else '?'})")
        if a.get("sizes") != b.get("sizes"):
            out.append(f"{split} image sizes {a.get('sizes')} -> {b.get('sizes')}")
    if not out and saved.get("cameras_sha256") != now.get("cameras_sha256"):
        out.append("the cameras or image files differ (same names and sizes)")
    return out
