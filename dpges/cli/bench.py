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
#: default output (relative to ./dpges-bench) of the scripted benchmarks
DEFAULT_OUT = {"kernels": "kernels.json", "train-lego": "train_lego"}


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
    model: Optional[Path] = field(default=None, metadata={"positional": True, "exists": True})
    """fps: the model.ply or training run folder to time; train-lego: the NeRF-Synthetic lego
    folder (required: the run trains it, about 30 minutes per mode on 2 cores); geometry: the mesh to
    score (from dpges mesh)."""
    data: Optional[Path] = field(default=None, metadata={"exists": True})
    """geometry: the scene folder (its mesh_gt.ply is the ground truth, its cameras decide what was seen)."""
    gt: Optional[Path] = field(default=None, metadata={"exists": True})
    """geometry: the ground-truth mesh (default: DATA/mesh_gt.ply, written by dpges synth)."""
    cameras: Literal["test", "orbit"] = "test"
    """fps: the dataset's test cameras (when the run's dataset is there) or an orbit around the model."""
    matrices: Optional[Path] = field(default=None, metadata={"exists": True})
    """fps: a text file of per-camera projection and view matrices as GES's eval program reads
    them (format: the dpges.eval.fps module docstring), instead of --cameras."""
    views: int = field(default=20, metadata={"min": 1})
    """fps: at most this many cameras (test views or orbit frames); geometry: normal maps of this many test views."""
    rounds: int = field(default=3, metadata={"min": 1})
    """fps: timed rounds over all cameras (the GES protocol uses 10)."""
    out: Optional[Path] = None
    """fps: JSON output (default: RUN/bench/fps.json, or fps.json beside the model.ply); geometry: output
    folder for geometry.json and normals.png (default: MESH_geometry/ beside the mesh)."""
    args: tuple[str, ...] = ()
    """Arguments passed to the kernels / train-lego script (use after `--`).  Their results go to
    ./dpges-bench/ unless `-- --out PATH` says otherwise (never into the source tree's
    benchmarks/results/ unless asked)."""

    def check(self) -> None:
        from dpges.configs import OptionError

        if self.which == "fps" and self.model is None:
            raise OptionError("bench fps needs the model: dpges bench fps MODEL_OR_RUN")
        if self.which == "geometry" and self.model is None:
            raise OptionError("bench geometry needs the mesh: dpges bench geometry MESH.ply --data SCENE")
        if self.which == "train-lego" and self.model is None and "--data" not in self.args:
            raise OptionError("bench train-lego needs the lego dataset folder: dpges bench train-lego "
                              "PATH/TO/nerf_synthetic/lego (it trains for about 30 minutes per mode)")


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
    args = list(cfg.args)
    if "--out" not in args:
        out = Path.cwd() / "dpges-bench" / DEFAULT_OUT[cfg.which]
        args += ["--out", str(out)]
        print(f"dpges bench {cfg.which}: results go to {out} (choose with `-- --out PATH`)", file=sys.stderr)
    if cfg.which == "train-lego" and cfg.model is not None:
        args += ["--data", str(cfg.model)]
    return subprocess.call([sys.executable, str(script), *args])
