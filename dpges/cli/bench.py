"""``dpges bench``: run a benchmark script from the source checkout's ``benchmarks/`` folder.

Benchmarks measure speed, memory and quality (they are not tests): each prints a table and
writes JSON under ``benchmarks/results/``.  See ``benchmarks/README.md``.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

BENCHMARKS = {"kernels": "kernels.py", "train-lego": "train_lego.py"}


@dataclass
class BenchConfig:
    """Run a benchmark: fps (frames per second of the OpenGL renderer for a model: `dpges bench fps
    MODEL_OR_RUN`), kernels (rasterizer speed/memory, reference vs compiled) or train-lego (DP-GES
    vs the GES-mode baseline on NeRF-Synthetic lego) or geometry (chamfer distance and normal
    consistency of a mesh from `dpges mesh` against the scene's ground truth: `dpges bench geometry
    MESH.ply --data SCENE`).  Extra arguments after `--` go to the
    kernels / train-lego scripts, e.g. `dpges bench kernels -- --sizes A`."""

    which: Literal["fps", "kernels", "train-lego", "geometry"]
    """Which benchmark to run."""
    model: Optional[Path] = field(default=None, metadata={"positional": True})
    """fps: the model.ply or training run folder to time; geometry: the mesh to score (dpges mesh)."""
    data: Optional[Path] = None
    """geometry: the scene folder (its mesh_gt.ply is the ground truth, its cameras decide what was seen)."""
    gt: Optional[Path] = None
    """geometry: the ground-truth mesh (default: DATA/mesh_gt.ply, written by dpges synth)."""
    cameras: Literal["test", "orbit"] = "test"
    """fps: the dataset's test cameras (when the run's dataset is there) or an orbit around the model."""
    matrices: Optional[Path] = None
    """fps: a text file of per-camera projection and view matrices as GES's eval program reads
    them (format: the dpges.eval.fps module docstring), instead of --cameras."""
    views: int = 20
    """fps: at most this many cameras (test views or orbit frames); geometry: normal maps of this many test views."""
    rounds: int = 3
    """fps: timed rounds over all cameras (the GES protocol uses 10)."""
    out: Optional[Path] = None
    """fps: JSON output (default: RUN/bench/fps.json, or fps.json beside the model.ply); geometry: output
    folder for geometry.json and normals.png (default: MESH_geometry/ beside the mesh)."""
    args: tuple[str, ...] = ()
    """Arguments passed to the kernels / train-lego script (use after `--`)."""


def benchmarks_dir() -> Path:
    import dpges

    d = Path(dpges.__file__).resolve().parents[1] / "benchmarks"
    if not d.is_dir():
        raise FileNotFoundError("the benchmarks ship with the source checkout (git clone); "
                                f"no benchmarks/ folder next to {Path(dpges.__file__).parent}")
    return d


def run_bench(cfg: BenchConfig) -> int:
    if cfg.which == "fps":
        from dpges.eval.fps import run_fps

        return run_fps(cfg)
    if cfg.which == "geometry":
        from dpges.eval.geometry import run_geometry

        return run_geometry(cfg)
    script = benchmarks_dir() / BENCHMARKS[cfg.which]
    return subprocess.call([sys.executable, str(script), *cfg.args])
