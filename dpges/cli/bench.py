"""``dpges bench``: run a benchmark script from the source checkout's ``benchmarks/`` folder.

Benchmarks measure speed, memory and quality (they are not tests): each prints a table and
writes JSON under ``benchmarks/results/``.  See ``benchmarks/README.md``.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

BENCHMARKS = {"kernels": "kernels.py", "train-lego": "train_lego.py"}


@dataclass
class BenchConfig:
    """Run a benchmark: kernels (rasterizer speed/memory, reference vs compiled) or train-lego
    (DP-GES vs the GES-mode baseline on NeRF-Synthetic lego).  Extra arguments after `--` go to
    the script, e.g. `dpges bench --which kernels -- --sizes A`."""

    which: Literal["kernels", "train-lego"] = "kernels"
    """Which benchmark to run."""
    args: tuple[str, ...] = ()
    """Arguments passed to the benchmark script (use after `--`)."""


def benchmarks_dir() -> Path:
    import dpges

    d = Path(dpges.__file__).resolve().parents[1] / "benchmarks"
    if not d.is_dir():
        raise FileNotFoundError("the benchmarks ship with the source checkout (git clone); "
                                f"no benchmarks/ folder next to {Path(dpges.__file__).parent}")
    return d


def run_bench(cfg: BenchConfig) -> int:
    script = benchmarks_dir() / BENCHMARKS[cfg.which]
    return subprocess.call([sys.executable, str(script), *cfg.args])
