"""``dpges train``: stages A -> B -> C with checkpoints, resume, logs and model.ply.

Run folder ``OUT``::

    config.json            the resolved configuration (what --resume checks and reuses)
    log.jsonl              one JSON object per logged iteration / event
    stages.json            per stage: done, iterations, seconds of training
    checkpoints/stage_X.pt        latest state of a running stage (atomic; every checkpoint_every
                                  iterations, on Ctrl-C and at the stage end)
    checkpoints/stage_X_result.pt the output a finished stage hands to the next
    model.ply              the final model (GES layout + dpges extensions)

A killed run loses at most ``checkpoint_every`` iterations: ``dpges train DATA OUT --resume``
reloads the saved configuration and the last checkpoint, RNG states included.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import time
from pathlib import Path

import torch

from dpges.configs import config_to_dict

from dpges.atomic import atomic_write_json

from .checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .common import Progress, RunLog
from .config import TrainConfig
from .densify import TrainingError

#: fields that may differ on --resume (they do not change the result's maths)
RUNTIME_FIELDS = {"resume", "device", "backend", "threads", "log_every", "data", "out"}


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda was asked for but torch sees no CUDA device")
    return torch.device(name)


def _load_config(cfg: TrainConfig, out: Path) -> TrainConfig:
    """Resolve (new run) or reload (resume) the configuration, refusing to clobber a run."""
    path = out / "config.json"
    if cfg.resume:
        if not path.exists():
            raise TrainingError(f"--resume: {path} does not exist; start the run without --resume")
        saved = json.loads(path.read_text())
        values = {f.name: saved.get(f.name, getattr(cfg, f.name)) for f in dataclasses.fields(TrainConfig)}
        for k in RUNTIME_FIELDS:
            values[k] = getattr(cfg, k)
        return TrainConfig(**values)
    if path.exists():
        raise TrainingError(f"{out} already holds a training run (config.json); pass --resume to continue it, "
                            "or choose another output folder")
    return cfg


def _make_stage(name: str, cfg: TrainConfig, data, device, results: dict):
    if name == "A":
        from .stage_a import StageA

        return StageA(cfg, data, device)
    if name == "B":
        from .stage_b import StageB, splat_points

        points = splat_points(results["A"]) if cfg.init_b == "splats" else None
        return StageB(cfg, data, device, points=points)
    from .stage_c import StageC

    a = results["A"]
    gaussians = results["B"] if cfg.gaussian_init == "mcmc" else a.leftovers
    return StageC(cfg, data, device, surfels=a.surfels, gaussians=gaussians, geo_ref=(a.depth_ref, a.normal_ref))


def _empty_stage(name: str, cfg, data, device, results: dict):
    """A stage object to load a checkpoint into (stage C is built from its own state)."""
    if name == "C":
        from .stage_c import StageC

        a = results["A"]
        return StageC(cfg, data, device, geo_ref=(a.depth_ref, a.normal_ref))
    return _make_stage(name, cfg, data, device, {})


class _Interrupt:
    """Turn the first Ctrl-C into a flag so the loop can checkpoint; a second one aborts."""

    def __init__(self):
        self.hit = False
        self._old = None

    def __enter__(self):
        def handler(signum, frame):
            if self.hit:
                raise KeyboardInterrupt
            self.hit = True
            print("\ndpges: interrupt received, saving a checkpoint (Ctrl-C again to abort)...", file=sys.stderr)

        try:
            self._old = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not the main thread (e.g. tests)
            self._old = None
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def train(cfg: TrainConfig, *, max_iterations: int | None = None, progress: bool = True) -> dict:
    """Run (or resume) the whole pipeline.  ``max_iterations`` stops after that many iterations in
    this call (counting all stages), leaving a checkpoint — used by tests to simulate a kill.

    Returns a summary dict (stage times, primitive counts, paths)."""
    from dpges.data.dataset import load_dataset
    from dpges.scene.ply import save_ply

    out = Path(cfg.out)
    cfg = _load_config(cfg, out)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    pre = cfg.resolve()
    data = load_dataset(cfg.data, downscale=cfg.downscale, background=cfg.background,
                        num_random_points=pre.init_points, seed=cfg.seed)
    rcfg = cfg.resolve(bounded=data.bounded)
    device = pick_device(rcfg.device)
    out.mkdir(parents=True, exist_ok=True)
    ckdir = out / "checkpoints"
    ckdir.mkdir(exist_ok=True)
    saved = config_to_dict(rcfg)
    if not (out / "config.json").exists():
        atomic_write_json(out / "config.json", saved)
    stages_path = out / "stages.json"
    stages_info = json.loads(stages_path.read_text()) if stages_path.exists() else {}
    names = ["A", "B", "C"] if rcfg.gaussian_init == "mcmc" else ["A", "C"]
    log = RunLog(out / "log.jsonl")
    results: dict = {}
    budget = max_iterations
    interrupted = False
    try:
        with _Interrupt() as intr:
            for name in names:
                res_path = ckdir / f"stage_{name}_result.pt"
                if res_path.exists():
                    results[name] = load_checkpoint(res_path)["result"]
                    continue
                ck = ckdir / f"stage_{name}.pt"
                info = stages_info.setdefault(name, {"done": False, "iterations": 0, "seconds": 0.0})
                if ck.exists():
                    sd = load_checkpoint(ck)
                    stage = _empty_stage(name, rcfg, data, device, results) if name == "C" else _make_stage(
                        name, rcfg, data, device, results)
                    stage.load_state_dict(sd["state"])
                    set_rng_state(sd["rng"])
                    print(f"dpges: resuming stage {name} at iteration {stage.iteration}/{stage.total}", file=sys.stderr)
                    log.write(stage=name, event="resumed", iter=stage.iteration)
                else:
                    stage = _make_stage(name, rcfg, data, device, results)

                def checkpoint(stage=stage, ck=ck, info=info):
                    save_checkpoint(ck, {"state": stage.state_dict(), "rng": rng_state(), "stage": stage.name})
                    info["iterations"] = stage.iteration
                    atomic_write_json(stages_path, stages_info)

                bar = Progress(name, stage.total, start=stage.iteration, enabled=progress)
                t_last = time.perf_counter()
                try:
                    while stage.iteration < stage.total:
                        if budget is not None and budget <= 0:
                            break
                        fields = stage.step()
                        now = time.perf_counter()
                        info["seconds"] += now - t_last
                        t_last = now
                        if budget is not None:
                            budget -= 1
                        it = stage.iteration
                        shown = {k: fields[k] for k in ("loss", "psnr", "n_surfels", "n_gaussians") if k in fields}
                        bar.update(1, **shown)
                        events = set(fields) - {"loss", "psnr", "n_surfels", "n_gaussians", "l_rgb", "l_s", "l_t",
                                                 "l_sd", "l_sn", "l_sdn"}
                        if it % rcfg.log_every == 0 or events or it == stage.total:
                            log.write(stage=name, iter=it, **fields)
                        if it % rcfg.checkpoint_every == 0 and it < stage.total:
                            checkpoint()
                        if intr.hit:
                            interrupted = True
                            break
                finally:
                    bar.close()
                if stage.iteration < stage.total:  # stopped early: keep the state, stop here
                    checkpoint()
                    interrupted = interrupted or budget is not None
                    break
                checkpoint()
                results[name] = stage.result()
                save_checkpoint(res_path, {"result": results[name]})
                info["done"] = True
                atomic_write_json(stages_path, stages_info)
                log.write(stage=name, event="stage_done", iterations=stage.iteration, seconds=info["seconds"])
    finally:
        log.close()
    summary = {"out": str(out), "stages": stages_info, "finished": "C" in results}
    if "C" in results:
        model = results["C"]
        save_ply(out / "model.ply", model)
        summary.update(n_surfels=model.num_surfels, n_gaussians=model.num_gaussians,
                       model_mb=(out / "model.ply").stat().st_size / 1e6)
    summary["interrupted"] = interrupted
    return summary


def run_train(cfg: TrainConfig) -> int:
    try:
        summary = train(cfg)
    except TrainingError as exc:
        print(f"dpges train: {exc}", file=sys.stderr)
        return 1
    if not summary["finished"]:
        print(f"dpges train: stopped; continue with `dpges train {cfg.data} {cfg.out} --resume`", file=sys.stderr)
        return 130
    st = summary["stages"]
    print(f"\ntrained {summary['out']}: {summary['n_surfels']} surfels + {summary['n_gaussians']} Gaussians, "
          f"model.ply {summary['model_mb']:.1f} MB; stage times: "
          + ", ".join(f"{k} {v['seconds']:.0f}s" for k, v in st.items()))
    print(f"evaluate with: dpges eval {summary['out']}")
    return 0
