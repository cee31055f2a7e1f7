"""``dpges bench WHICH``: the benchmarks, run from the installed package (no checkout needed).

Benchmarks measure quality, speed and memory (they are not tests): each prints a table and
writes JSON (results go to ``./dpges-bench/`` unless ``--out`` says otherwise).  Which command
regenerates which table: ``benchmarks/README.md``.

* ``quality``  — the paper's tables over variants and seeds (:mod:`dpges.bench.quality`);
* ``popping``  — temporal consistency along a smooth path (:mod:`dpges.bench.popping`);
* ``report``   — one self-contained HTML page of the above (:mod:`dpges.bench.report`);
* ``fps``      — frames per second of the OpenGL renderer for a model (:mod:`dpges.eval.fps`);
* ``kernels``  — rasterizer speed / memory, reference vs compiled (:mod:`dpges.bench.kernels`);
* ``geometry`` — chamfer distance and normal consistency of a mesh (:mod:`dpges.eval.geometry`).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

#: benchmark -> (module, config class, run function, one-line summary)
BENCH_COMMANDS: dict[str, tuple[str, str, str, str]] = {
    "quality": ("dpges.bench.quality", "QualityConfig", "run_quality",
                "train/reuse every variant x seed on datasets; PSNR/SSIM/LPIPS tables with spreads"),
    "popping": ("dpges.bench.popping", "PoppingConfig", "run_popping",
                "temporal consistency (FLIP after exact-flow warping) of models along a smooth path"),
    "report": ("dpges.bench.report", "ReportConfig", "run_report",
               "one self-contained HTML page of the quality tables, curves, images and popping"),
    "train-profile": ("dpges.bench.train_profile", "ProfileConfig", "run_train_profile",
                      "where a training iteration's time goes, per stage and thread count"),
    "fps": ("dpges.cli.bench", "BenchConfig", "run_bench", "frames per second of the OpenGL renderer for a model"),
    "kernels": ("dpges.cli.bench", "BenchConfig", "run_bench",
                "rasterizer speed and memory, PyTorch reference vs compiled kernels"),
    "geometry": ("dpges.cli.bench", "BenchConfig", "run_bench",
                 "chamfer distance and normal consistency of a mesh against the scene's ground truth"),
}


@dataclass
class BenchConfig:
    """Run a benchmark: `dpges bench WHICH --help` for each one's options.  quality (the paper's
    tables: variants x seeds x datasets), popping (temporal consistency along a smooth path), report
    (an HTML page of both), fps (OpenGL frames per second of a model: `dpges bench fps MODEL_OR_RUN`),
    kernels (rasterizer speed/memory, reference vs compiled; its options after `--`, e.g. `dpges bench
    kernels -- --sizes A`), geometry (chamfer distance and normal consistency of a mesh from `dpges
    mesh` against the scene's ground truth: `dpges bench geometry MESH.ply --data SCENE`)."""

    which: Literal["fps", "kernels", "geometry"]
    """Which benchmark to run."""
    model: Optional[Path] = field(default=None, metadata={"positional": True, "exists": True})
    """fps: the model.ply or training run folder to time; geometry: the mesh to score (from dpges mesh)."""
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
    """kernels: arguments for the kernel benchmark (use after `--`).  Its results go to
    ./dpges-bench/kernels.json unless `-- --out PATH` says otherwise."""

    def check(self) -> None:
        from dpges.configs import OptionError

        if self.which == "fps" and self.model is None:
            raise OptionError("bench fps needs the model: dpges bench fps MODEL_OR_RUN")
        if self.which == "geometry" and self.model is None:
            raise OptionError("bench geometry needs the mesh: dpges bench geometry MESH.ply --data SCENE")


def run_bench(cfg: BenchConfig) -> int:
    if cfg.which == "fps":
        from dpges.eval.fps import run_fps

        return run_fps(cfg)
    if cfg.which == "geometry":
        from dpges.eval.geometry import run_geometry

        return run_geometry(cfg)
    args = list(cfg.args)
    if "--out" not in args:
        out = Path.cwd() / "dpges-bench" / "kernels.json"
        args += ["--out", str(out)]
        print(f"dpges bench kernels: results go to {out} (choose with `-- --out PATH`)", file=sys.stderr)
    return subprocess.call([sys.executable, "-m", "dpges.bench.kernels", *args])
