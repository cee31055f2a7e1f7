"""``dpges bench train-profile``: where a training iteration's time goes, per stage and thread count.

For each stage (A, B, C) it builds the stage as ``dpges train`` does (with ``--run``: each stage
from the run's latest checkpoint of it, else from the run's stage results; without: A from its
initial points and B, C from a short stage A trained here), moves it to
the middle of its schedule (``--at``, so the scheduled densification of that phase fires at its
own interval), warms up, and times ``--iters`` iterations at each ``--threads`` count.  The time of
every iteration is split by wrapping the functions that do each job (no change to the maths):

* ``kernels_fwd`` / ``kernels_bwd`` — the compiled kernels' autograd functions (projection,
  colour, peel, splat, 2DGS and 3DGS rasterizers), forward and backward;
* ``autograd_other`` — the rest of ``loss.backward()`` (torch ops: SSIM, activations, losses);
* ``optimizer`` — the Adam step and zero_grad over all parameter groups;
* ``densify`` — densification statistics, densify / prune / relocate / add / split, opacity
  reset, MCMC position noise;
* ``losses`` — the loss forward (L1 + D-SSIM, L_s, L_scale, L_t, L_normal, L_geo);
* ``data`` — fetching the training image (decoded once, then cached);
* ``other`` — everything else: Python, parameter activation, small tensor ops, allocations.

Threads are split as ``dpges train`` splits them (``dpges.kernels._build.kernel_threads``): the
compiled kernels on ``--threads``, torch's own ops on one.  Reports the median ms per iteration of
each part, of each compiled kernel's forward and backward (``kernels_median_ms``) and the peak
resident memory, as tables and JSON.  It is the evidence for training-speed work: compare two revisions on one machine in the
same session (docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import contextlib
import functools
import resource
import statistics
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import torch

__all__ = ["ProfileConfig", "run_train_profile", "profile_stage", "PARTS"]

PARTS = ("kernels_fwd", "kernels_bwd", "autograd_other", "optimizer", "densify", "losses", "data", "other")


@dataclass
class ProfileConfig:
    """Profile training iterations: per stage (A, B, C) and thread count, the median time per
    iteration split into compiled kernels forward / backward, the rest of autograd, the optimizer
    step, densification, losses, data loading and everything else (Python, small ops,
    allocations), with peak memory.  Prints a table, writes JSON."""

    data: Path = field(metadata={"exists": True})
    """Dataset folder (e.g. NeRF-Synthetic lego 200x200)."""
    run: Optional[Path] = field(default=None, metadata={"exists": True})
    """A training run of this dataset (same preset and mode): each stage starts from the run's latest
    checkpoint of that stage (the primitive counts it really trains with: a finished run's stage C
    holds all its Gaussians, the stage-B result only the initial ones), else from the run's stage
    results; default: stage A from its initial points, B and C from a short stage A trained here."""
    preset: Literal["cpu", "paper", "tiny"] = "cpu"
    """Preset of the stages profiled (ignored for what --run fixes)."""
    mode: Literal["full", "base", "ges"] = "full"
    """Mode of the stages profiled."""
    stages: tuple[str, ...] = ("A", "B", "C")
    """Stages to profile."""
    threads: tuple[int, ...] = (1, 2)
    """Thread counts to profile at (the compiled kernels' threads; torch's own ops run on one, as in
    dpges train)."""
    iters: int = field(default=60, metadata={"min": 1})
    """Timed iterations per stage and thread count."""
    warmup: int = field(default=5, metadata={"min": 0})
    """Untimed iterations first (kernel build and load, first touch)."""
    at: float = field(default=0.5, metadata={"min": 0, "lt": 1})
    """Where in each stage's schedule the timed window starts (fraction of the stage)."""
    out: Path = Path("dpges-bench/train_profile.json")
    """JSON output."""

    def check(self) -> None:
        from dpges.configs import OptionError

        bad = [s for s in self.stages if s not in ("A", "B", "C")]
        if bad:
            raise OptionError(f"--stages {' '.join(bad)}: stages are A, B and C")
        if any(t < 1 for t in self.threads):
            raise OptionError("--threads: thread counts must be >= 1")
        if self.mode != "full" and "B" in self.stages:
            raise OptionError(f"--stages B: mode {self.mode} has no stage B (its Gaussians are stage A's leftovers)")


class _Clock:
    """Accumulates seconds per part; ``wrap`` times a callable into a part (outermost call only)."""

    def __init__(self):
        self.t = defaultdict(float)
        self.kernels = defaultdict(float)  # "<autograd function>.<forward|backward>" -> seconds
        self._depth = 0

    def wrap(self, part: str, fn, *, outer: bool = False, kernel: str | None = None):
        """``outer``: a total that contains other parts (``Tensor.backward``): timed without
        hiding the parts inside it.  ``kernel``: also credit the time to this kernel's own line."""
        @functools.wraps(fn)
        def timed(*a, **k):
            if outer:
                t0 = time.perf_counter()
                try:
                    return fn(*a, **k)
                finally:
                    self.t[part] += time.perf_counter() - t0
            if self._depth:
                return fn(*a, **k)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                self.t[part] += dt
                if kernel is not None:
                    self.kernels[kernel] += dt
                self._depth -= 1

        return timed


def _targets():
    """(owner, attribute, part) of every function wrapped: the stage modules' own references."""
    from dpges.kernels import _colour_cpp, _peel_cpp, _projection_cpp, _splat_cpp, raster2dgs, raster3dgs
    from dpges.data.dataset import SceneData
    from dpges.train import optim, stage_a, stage_b, stage_c

    fns = [_colour_cpp._ColourFn, _colour_cpp._ColourAtFn, _peel_cpp._SurfelPeelFn, _projection_cpp._SurfelsFn,
           _projection_cpp._GaussiansFn, _splat_cpp._GaussianSplatFn, raster2dgs._Raster2DGSCpp,
           raster3dgs._Raster3DGSCpp]
    out = [(f, "forward", "kernels_fwd") for f in fns] + [(f, "backward", "kernels_bwd") for f in fns]
    out += [(optim.ParamStore, "step", "optimizer"), (optim.ParamStore, "zero_grad", "optimizer"),
            (SceneData, "image", "data")]
    for mod, names in ((stage_a, ("densify_and_prune", "reset_opacity")), (stage_b, ("position_noise",))):
        out += [(mod, n, "densify") for n in names if hasattr(mod, n)]
    out += [(stage_a.DensifyStats, "add", "densify"), (stage_b.StageB, "_scheduled", "densify"),
            (stage_c.StageC, "_scheduled", "densify")]
    for mod in (stage_a, stage_b, stage_c):
        out += [(mod, n, "losses") for n in ("rgb_loss", "l1", "surfel_scale_loss", "transmittance_loss",
                                             "normal_consistency_loss", "normal_consistency_from_depth", "geo_loss")
                 if hasattr(mod, n)]
    return out


@contextlib.contextmanager
def instrumented(clock: _Clock):
    """Wrap every target (and ``Tensor.backward``, as the ``backward`` total) for the duration."""
    saved = []
    try:
        for owner, name, part in _targets():
            orig = owner.__dict__[name] if name in owner.__dict__ else getattr(owner, name)
            raw = orig.__func__ if isinstance(orig, staticmethod) else orig
            kernel = f"{owner.__name__}.{name}" if part.startswith("kernels_") else None
            wrapped = clock.wrap(part, raw, kernel=kernel)
            setattr(owner, name, staticmethod(wrapped) if isinstance(orig, staticmethod) else wrapped)
            saved.append((owner, name, orig))
        orig_bwd = torch.Tensor.backward
        torch.Tensor.backward = clock.wrap("backward", orig_bwd, outer=True)
        saved.append((torch.Tensor, "backward", orig_bwd))
        yield clock
    finally:
        for owner, name, orig in reversed(saved):
            setattr(owner, name, orig)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def profile_stage(stage, iters: int, warmup: int) -> dict:
    """Time ``iters`` iterations of a built stage (after ``warmup``): median ms per part."""
    for _ in range(warmup):
        stage.step()
    rows, kernel_rows = [], []
    for _ in range(iters):
        clock = _Clock()
        with instrumented(clock):
            t0 = time.perf_counter()
            stage.step()
            total = time.perf_counter() - t0
        t = dict(clock.t)
        t["autograd_other"] = max(t.pop("backward", 0.0) - t.get("kernels_bwd", 0.0), 0.0)
        t["other"] = max(total - sum(t.get(p, 0.0) for p in PARTS if p != "other"), 0.0)
        t["total"] = total
        rows.append(t)
        kernel_rows.append(dict(clock.kernels))
    med = {p: 1000.0 * statistics.median(r.get(p, 0.0) for r in rows) for p in (*PARTS, "total")}
    names = sorted({k for r in kernel_rows for k in r})
    kernels = {k: 1000.0 * statistics.median(r.get(k, 0.0) for r in kernel_rows) for k in names}
    mean_total = 1000.0 * statistics.fmean(r["total"] for r in rows)
    return {"median_ms": med, "kernels_median_ms": kernels, "mean_total_ms": mean_total, "iters": iters,
            "densify_share_of_mean": statistics.fmean(r.get("densify", 0.0) for r in rows) * 1000.0 / mean_total}


def _build(name: str, cfg, data, results: dict, at: float, run: Optional[Path] = None):
    """(the stage as ``dpges train`` builds it, moved to ``at`` of its schedule; where it started).
    A stage is restored from ``run``'s ``checkpoints/stage_<name>.pt`` when there: built from its
    inputs, stage A would hold a fifth of the splats it trains with (4k against the cpu preset's
    25k cap on lego) and stage C the 25k Gaussians of stage B instead of the 40k it grows to."""
    from dpges.train.checkpoint import load_checkpoint
    from dpges.train.pipeline import _make_stage

    stage = _make_stage(name, cfg, data, torch.device("cpu"), results)
    ck = Path(run) / "checkpoints" / f"stage_{name}.pt" if run is not None else None
    start = "its inputs"
    if ck is not None and ck.exists():
        stage.load_state_dict(load_checkpoint(ck)["state"])
        start = f"{ck.name} at iteration {stage.iteration}"
    stage.iteration = int(stage.total * at)
    return stage, start


def _check_run_matches(cfg: ProfileConfig) -> None:
    """A --run trained with another preset or mode would load (or fail to load) stages of another
    shape; say so by name instead."""
    import json

    from dpges.configs import OptionError

    if cfg.run is None or not (Path(cfg.run) / "config.json").exists():
        return
    saved = json.loads((Path(cfg.run) / "config.json").read_text())
    for key in ("preset", "mode"):
        if key in saved and saved[key] != getattr(cfg, key):
            raise OptionError(f"--run {cfg.run} was trained with --{key} {saved[key]}, not {getattr(cfg, key)}: "
                              f"pass --{key} {saved[key]}")


def run_train_profile(cfg: ProfileConfig) -> int:
    from dpges.atomic import atomic_write_json, json_safe
    from dpges.bench.machine import code_revision, machine_info
    from dpges.configs import validate_config
    from dpges.kernels._build import kernel_threads
    from dpges.data.dataset import load_dataset
    from dpges.train.checkpoint import load_checkpoint
    from dpges.train.config import TrainConfig

    validate_config(cfg)
    _check_run_matches(cfg)
    tcfg = TrainConfig(data=cfg.data, out=Path(cfg.out).parent / "unused", preset=cfg.preset, mode=cfg.mode)
    rcfg = tcfg.resolve(bounded=None)
    data = load_dataset(cfg.data, num_random_points=rcfg.init_points, seed=rcfg.seed)
    rcfg = tcfg.resolve(bounded=data.bounded)
    results: dict = {}
    if cfg.run is not None:
        for name in ("A", "B"):
            p = Path(cfg.run) / "checkpoints" / f"stage_{name}_result.pt"
            if p.exists():
                results[name] = load_checkpoint(p)["result"]
    if "A" not in results and any(s in cfg.stages for s in ("B", "C")):
        from dpges.train.stage_a import StageA

        print("dpges bench train-profile: no --run: training a short stage A for the later stages' inputs",
              file=sys.stderr)
        a = StageA(rcfg, data, "cpu")
        for _ in range(max(50, cfg.iters)):
            a.step()
        results["A"] = a.result()
    if "C" in cfg.stages and rcfg.gaussian_init == "mcmc" and "B" not in results and "B" not in cfg.stages:
        results["B"] = _build("B", rcfg, data, results, 0.0)[0].result()  # its initial Gaussians
    doc = {"benchmark": "train-profile", "data": str(cfg.data), "run": str(cfg.run) if cfg.run else None,
           "preset": cfg.preset, "mode": cfg.mode, "at": cfg.at, "machine": machine_info(), "revision": code_revision(),
           "parts": list(PARTS), "parts_doc": "see the dpges.bench.train_profile module docstring", "stages": {}}
    for name in sorted(cfg.stages):
        for threads in cfg.threads:
            stage, start = _build(name, rcfg, data, results, cfg.at, cfg.run)
            with kernel_threads(threads):  # as dpges train runs them
                res = profile_stage(stage, cfg.iters, cfg.warmup)
            res["peak_rss_mb"] = _peak_rss_mb()
            res["primitives"] = _count(stage)
            res["start"] = start
            doc["stages"].setdefault(name, {})[str(threads)] = res
            print(f"stage {name}, {threads} thread(s): {res['median_ms']['total']:.1f} ms/iteration", file=sys.stderr)
            if name == "B" and "B" not in results:
                results["B"] = stage.result()
    out = Path(cfg.out)
    atomic_write_json(out, json_safe(doc))
    print(format_table(doc))
    print(f"wrote {out}")
    return 0


def _count(stage) -> dict:
    store = stage.store
    counts = {}
    for key, label in (("a.means", "splats"), ("g.means", "gaussians"), ("s.means", "surfels")):
        if key in store.tensors:
            counts[label] = int(store[key].shape[0])
    return counts


def format_table(doc: dict) -> str:
    head = ["stage", "threads", *PARTS, "total ms", "peak MB", "primitives", "started from"]
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for name, by_t in doc["stages"].items():
        for t, r in by_t.items():
            m = r["median_ms"]
            prims = ", ".join(f"{v} {k}" for k, v in r["primitives"].items())
            lines.append(" | ".join([name, t, *(f"{m[p]:.1f}" for p in PARTS), f"{m['total']:.1f}",
                                     f"{r['peak_rss_mb']:.0f}", prims, r.get("start", "?")]))
    lines += ["", "compiled kernels, median ms per iteration (autograd function.pass):", "",
              "stage | threads | kernel | ms", "--- | --- | --- | ---"]
    for name, by_t in doc["stages"].items():
        for t, r in by_t.items():
            for k, v in sorted(r.get("kernels_median_ms", {}).items(), key=lambda kv: -kv[1]):
                lines.append(f"{name} | {t} | {k} | {v:.1f}")
    return "\n".join(lines)
