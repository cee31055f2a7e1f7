"""The popping benchmark (temporal consistency, docs/METHOD.md §16): ``run_popping(PoppingConfig)``.

Every model renders the same smooth path through the dataset's first test poses
(:func:`dpges.render.offline.interpolated_path`); frame t is warped onto frame t + k with the
exact flow from the rendered depth and the known cameras and compared with LDR-FLIP on the
pixels seen in both (:mod:`dpges.eval.temporal`); the score for offset k is the mean over frame
pairs.  Prints a table and writes JSON (per-frame curves, the path, the model paths) atomically.

The exact-flow warp departs from StopThePop's RAFT optical-flow protocol: the numbers compare
models scored by this tool, not published ꟻLIP_1 / ꟻLIP_7 values.

``python -m dpges.bench.popping MODEL... --data D`` runs it outside the ``dpges`` command.
"""

from __future__ import annotations

import sys
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

__all__ = ["PoppingConfig", "run_popping", "main"]


@dataclass
class PoppingConfig:
    """Temporal consistency ("popping") of one or more models: each renders the same smooth path
    through consecutive test poses; frame t is warped onto frame t+k with the exact flow from the
    rendered depth and the cameras, and LDR-FLIP is averaged over the pixels seen in both frames
    (lower is better; k = 1 short range, k = 7 long range).  Prints a table and writes JSON with
    the per-frame curves.  The exact flow departs from StopThePop's optical-flow protocol: the
    numbers are comparable only within this tool."""

    models: tuple[Path, ...]
    """model.ply files or training run folders, all rendered along the same path."""
    data: Optional[Path] = field(default=None, metadata={"exists": True})
    """Dataset whose test poses make the path (default: the runs' dataset, from their config.json)."""
    between: int = field(default=7, metadata={"min": 0, "max": 10_000})
    """Frames interpolated between consecutive test poses (rotation slerp, centre lerp)."""
    poses: int = field(default=10, metadata={"min": 2, "max": 100_000})
    """Use the first N test poses, in the dataset's order."""
    offsets: tuple[int, ...] = field(default=(1, 7), metadata={"min": 1, "max": 100_000})
    """Frame offsets k: frame t is warped onto frame t+k (1: short range, 7: long range)."""
    out: Path = Path("dpges-bench/popping.json")
    """JSON output (relative paths from the current folder)."""
    backend: Literal["auto", "cpp", "torch"] = "auto"
    """Rasterizer implementation of the dpges renderer."""
    progress: bool = True
    """Show a progress bar per model."""

    def check(self) -> None:
        from dpges.configs import OptionError

        if not self.models:
            raise OptionError("MODELS: give at least one model.ply or training run folder")
        for p in self.models:
            if not Path(p).expanduser().exists():
                raise OptionError(f"MODELS {p}: no such file or folder; give a model.ply or a training run folder")
        if Path(self.out).suffix.lower() != ".json":
            raise OptionError(f"--out {self.out}: the results are written as JSON; give a path ending in .json")


def _path_dataset(cfg: PoppingConfig, opened: list):
    """(dataset, its path) for the path's cameras: --data, else the runs' (one) dataset."""
    from dpges.data.dataset import DatasetError

    if cfg.data is not None:
        return opened[0].dataset(cfg.data), Path(cfg.data)
    known = {}
    for o in opened:
        d = o.run_config.get("data")
        if d is not None:
            known.setdefault(str(Path(d).expanduser().resolve()), o)
    if not known:
        raise DatasetError(f"no dataset is known for {cfg.models[0]} (no run config.json names one); pass "
                           "--data DATASET_FOLDER")
    if len(known) > 1:
        raise DatasetError(f"the models were trained on different datasets ({', '.join(sorted(known))}); pass "
                           "--data DATASET_FOLDER to choose the path's test poses")
    (o,) = known.values()
    return o.dataset(), Path(o.run_config["data"])


def _model_curves(opened, cams: list, bg, offsets: list[int], backend: str, progress: bool, label: str) -> dict:
    """Render the path with one model; offset -> per-pair curve (NaN: skipped)."""
    import numpy as np
    from tqdm import tqdm

    from dpges.eval.temporal import pair_flip
    from dpges.render.rgbd import rgbd_renderer

    draw = rgbd_renderer(opened, backend)
    keep = max(offsets) + 1
    recent: deque = deque(maxlen=keep)  # (index, rgb, depth, camera) of the last frames
    curves = {k: [] for k in offsets}
    for t, cam in enumerate(tqdm(cams, desc=f"popping {label}", unit="frame", file=sys.stderr,
                                 disable=not progress)):
        rgb, depth = draw(cam, bg)
        rgb = rgb.clamp(0.0, 1.0).cpu().numpy().astype(np.float32)  # as dpges eval clamps renders
        depth = depth.cpu().numpy().astype(np.float32)
        recent.append((t, rgb, depth, cam))
        for k in offsets:
            if t - k >= 0:
                _, s_rgb, s_depth, s_cam = recent[-1 - k]
                curves[k].append(pair_flip(s_rgb, s_depth, rgb, depth, s_cam, cam))
    return curves


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def run_popping(cfg: PoppingConfig) -> int:
    """Run the benchmark (see the module docstring); returns 0.  Raises OptionError for bad options,
    DatasetError / SceneError / OSError (with the file name) for unusable inputs."""
    import importlib.metadata

    from dpges.atomic import atomic_write_json, check_writable, json_safe
    from dpges.configs import OptionError, validate_config
    from dpges.data.dataset import DatasetError
    from dpges.eval import temporal
    from dpges.render.model import open_model
    from dpges.render.offline import interpolated_path

    validate_config(cfg)
    out = Path(cfg.out)
    check_writable(out.parent)  # before anything is rendered
    offsets = sorted(dict.fromkeys(int(k) for k in cfg.offsets))
    opened = [open_model(Path(p)) for p in cfg.models]
    data, data_path = _path_dataset(cfg, opened)
    views = data.test[: cfg.poses]
    if len(views) < 2:
        raise DatasetError(f"{data_path} has {len(data.test)} test view(s); the popping path interpolates "
                           "consecutive test poses and needs at least 2: pass --data with a dataset that has more")
    cams = interpolated_path([v.camera for v in views], cfg.between)
    if len(cams) <= offsets[-1]:
        raise OptionError(f"--offsets {offsets[-1]}: the path has only {len(cams)} frames ({len(views)} poses, "
                          f"--between {cfg.between}); raise --between or --poses, or use a smaller offset")
    bg = tuple(float(c) for c in data.background)

    rows = []
    for path, o in zip(cfg.models, opened):
        label = Path(path).name if Path(path).name != "model.ply" else f"{Path(path).parent.name}/model.ply"
        curves = _model_curves(o, cams, bg, offsets, cfg.backend, cfg.progress, label)
        s = o.settings
        rows.append({
            "model": str(path), "ply": str(o.path),
            "surfels": o.model.num_surfels, "gaussians": o.model.num_gaussians,
            "render_settings": {"num_layers": s.num_layers, "rim_weight": s.rim_weight,
                                "source": o.settings_source},
            "offsets": {str(k): {**temporal.curve_summary(curves[k]), "curve": curves[k]} for k in offsets},
        })

    try:
        flip_version = importlib.metadata.version("flip-evaluator")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - pair_flip needs it
        flip_version = "unknown"
    ref = cams[0]
    doc = {
        "benchmark": "popping",
        "protocol": {
            "description": "frame t warped onto frame t+k with the exact flow from rendered depth and the known "
                           "cameras; mean LDR-FLIP over pixels seen in both frames; score = mean over frame pairs",
            "departure": "exact flow and a depth occlusion test instead of StopThePop's RAFT optical flow and "
                         "flow-consistency mask; no 20 px border, no mask shared across models, no per-pixel "
                         "minimum subtraction: comparable only within dpges bench popping",
            "depth_rel_tol": temporal.DEPTH_REL_TOL, "depth_abs_tol": temporal.DEPTH_ABS_TOL,
            "min_valid_fraction": temporal.MIN_VALID_FRACTION,
            "flip": f"flip-evaluator {flip_version}, LDR, default viewing conditions (67 pixels per degree)",
            "depth": "surfel depth D_s where 1 - T_K > 0.5 (dpges.render.rgbd)",
        },
        "path": {"data": str(data_path), "poses": [v.name for v in views], "between": cfg.between,
                 "frames": len(cams), "width": ref.width, "height": ref.height, "background": list(bg)},
        "offsets": offsets,
        "backend": cfg.backend,
        "models": rows,
    }
    atomic_write_json(out, json_safe(doc))

    head = ["model"] + [f"FLIP@{k}" for k in offsets] + ["frames", "skipped pairs"]
    table = [[r["model"]] + [_fmt(r["offsets"][str(k)]["mean"]) for k in offsets]
             + [str(len(cams)), "/".join(str(r["offsets"][str(k)]["skipped"]) for k in offsets)] for r in rows]
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    for t in table:
        print("  ".join(c.ljust(w) for c, w in zip(t, widths)))
    print(f"popping: {len(cams)} frames through {len(views)} test poses of {data_path} (--between {cfg.between}); "
          f"exact-flow FLIP, comparable only within this tool; wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m dpges.bench.popping MODEL... [--data D] ...`` (exit 2: bad option, 1: error)."""
    import argparse

    from dpges.cli import errors
    from dpges.configs import OptionError, add_dataclass_arguments, dataclass_from_args, validate_config

    parser = argparse.ArgumentParser(prog="python -m dpges.bench.popping", description=PoppingConfig.__doc__)
    add_dataclass_arguments(parser, PoppingConfig)
    cfg = dataclass_from_args(PoppingConfig, parser.parse_args(argv))
    try:
        validate_config(cfg)
        return run_popping(cfg)
    except OptionError as exc:
        print(f"popping: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        if not errors.is_expected(exc):
            raise
        print(f"popping: error: {errors.describe(exc)}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
