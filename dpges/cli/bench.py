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
    vs the GES-mode baseline on NeRF-Synthetic lego).  Extra arguments after `--` go to the
    kernels / train-lego scripts, e.g. `dpges bench kernels -- --sizes A`."""

    which: Literal["fps", "kernels", "train-lego"]
    """Which benchmark to run."""
    model: Optional[Path] = field(default=None, metadata={"positional": True})
    """fps: the model.ply or training run folder to time."""
    cameras: Literal["test", "orbit"] = "test"
    """fps: the dataset's test cameras (when the run's dataset is there) or an orbit around the model."""
    matrices: Optional[Path] = None
    """fps: a text file of per-camera projection and view matrices as GES's eval program reads
    them (format: the dpges.eval.fps module docstring), instead of --cameras."""
    views: int = 20
    """fps: at most this many cameras (test views or orbit frames)."""
    rounds: int = 3
    """fps: timed rounds over all cameras (the GES protocol uses 10)."""
    out: Optional[Path] = None
    """fps: JSON output (default: RUN/bench/fps.json, or fps.json beside the model.ply)."""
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
    script = benchmarks_dir() / BENCHMARKS[cfg.which]
    return subprocess.call([sys.executable, str(script), *cfg.args])
