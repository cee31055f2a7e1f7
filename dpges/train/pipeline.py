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

import contextlib
import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path

import torch

from dpges.configs import config_to_dict, given_options, option_name

from dpges.atomic import atomic_write_json
from dpges.kernels._build import kernel_threads

from dpges.data.reader_options import reader_options

from .checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .common import Progress, RunLog
from .config import BASELINE_STAGE, STAGES, TrainConfig
from .densify import TrainingError

#: options that may differ on --resume and are applied (they do not change the result's maths;
#: ``data`` may name a moved copy of the same dataset, checked by its fingerprint)
RUNTIME_FIELDS = {"resume", "device", "backend", "threads", "log_every", "checkpoint_every", "data", "out",
                  "print_config", "reuse_stages"}
#: the compiled kernels a baseline mode uses (other modes use all of them)
STAGE_KERNELS = {"3dgs": ["dpges_projection", "dpges_colour", "dpges_raster3dgs", "dpges_image_loss"],
                 "2dgs": ["dpges_projection", "dpges_colour", "dpges_raster2dgs", "dpges_image_loss"]}
#: options that only say where something is cached: they may differ on resume (the dataset
#: fingerprint still checks what is read from there); when not given, the run's value is kept
PLACE_FIELDS = {"undistort_dir"}


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda was asked for but torch sees no CUDA device")
    return torch.device(name)


def _read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TrainingError(f"{path} is unreadable ({exc}); restore it or start a new run in another folder") from None
    if not isinstance(value, dict):
        raise TrainingError(f"{path} does not hold a JSON object; restore it or start a new run in another folder")
    return value


def _load_config(cfg: TrainConfig, out: Path) -> TrainConfig:
    """Resolve (new run) or reload (resume) the configuration, refusing to clobber a run.

    On ``--resume`` every option the user gave is compared with the run's config.json: the
    runtime options (``RUNTIME_FIELDS``) are applied, any other difference stops with a message
    naming each option (a resumed run must be the run it started as).  ``PLACE_FIELDS`` (cache
    locations) may differ too; the run's value is kept unless one is given."""
    path = out / "config.json"
    if cfg.resume:
        if not path.exists():
            raise TrainingError(f"--resume: {path} does not exist; start the run without --resume")
        saved = _read_json(path)
        names = {f.name for f in dataclasses.fields(TrainConfig) if f.init and not f.name.startswith("_")}
        unknown = sorted(set(saved) - names)
        if unknown:
            raise TrainingError(f"--resume: {path} has options this version does not know ({', '.join(unknown)}); "
                                "resume it with the dpges version that started it")
        given = config_to_dict(cfg)
        typed = dict(given)
        given.update(_baseline_iterations(cfg, saved, names))

        def shown(k):  # a baseline's iterations: what was typed and what it resolves to
            return _show(typed[k]) + (f" (= {given[k]} in mode {saved['mode']})" if typed[k] != given[k] else "")

        diffs = [f"{option_name(k)} {shown(k)} (the run has {_show(saved.get(k))})"
                 for k in sorted(given_options(cfg) - RUNTIME_FIELDS - PLACE_FIELDS)
                 if k in saved and given[k] != saved[k]]
        if diffs:
            raise TrainingError(
                f"--resume: {out} was started with other options: {'; '.join(diffs)}. Resume without them "
                f"(runtime options may change: {', '.join(option_name(k) for k in sorted((RUNTIME_FIELDS | PLACE_FIELDS) - {'data', 'out', 'resume'}))}), "
                "or start a new run in another folder with the new options")
        values = {k: saved.get(k, getattr(cfg, k)) for k in names}
        for k in RUNTIME_FIELDS | (PLACE_FIELDS & given_options(cfg)):
            values[k] = getattr(cfg, k)
        values["data"] = Path(cfg.data)
        try:
            resumed = TrainConfig(**values)
            resumed.validate()
        except (TypeError, ValueError) as exc:
            raise TrainingError(f"--resume: {path} holds an invalid configuration ({exc}); "
                                "restore it or start a new run in another folder") from None
        return resumed
    if path.exists():
        raise TrainingError(f"{out} already holds a training run (config.json); pass --resume to continue it, "
                            "or choose another output folder")
    return cfg


def _baseline_iterations(cfg: TrainConfig, saved: dict, names: set) -> dict:
    """A baseline run (3dgs, 2dgs) saves its stage lengths resolved (A + B + C in its one stage):
    the --iters-a/-b/-c given on --resume are resolved the same way before they are compared."""
    iters = {"iters_a", "iters_b", "iters_c"}
    typed = given_options(cfg) & iters
    if saved.get("mode") not in BASELINE_STAGE or not typed or ("mode" in given_options(cfg) and cfg.mode != saved["mode"]):
        return {}
    probe = {k: saved[k] for k in names if k in saved}
    probe.update({k: (getattr(cfg, k) if k in typed else None) for k in iters})
    probe.update(data=Path(cfg.data), out=Path(cfg.out), undistort_dir=saved.get("undistort_dir"),
                 reuse_stages=None)
    try:
        resolved = TrainConfig(**probe).resolve(bounded=True)
    except (TypeError, ValueError):
        return {}
    return {k: getattr(resolved, k) for k in typed}


def _show(v) -> str:
    return "none" if v is None else (" ".join(map(str, v)) if isinstance(v, list) else str(v))


def _check_dataset(out: Path, data, *, resume: bool) -> None:
    """Save the dataset fingerprint (new run) or check it (resume; DatasetError on a mismatch)."""
    from dpges.data.dataset import DatasetError
    from dpges.data.fingerprint import dataset_fingerprint, fingerprint_differences

    now = dataset_fingerprint(data)
    path = out / "dataset.json"
    if resume and path.exists():
        diffs = fingerprint_differences(_read_json(path), now)
        if diffs:
            raise DatasetError(f"--resume: {data.root} is not the dataset {out} was trained on ({'; '.join(diffs)}); "
                               "pass the run's dataset, or start a new run in another folder")
        return
    atomic_write_json(path, now)


def _check_settings(rcfg: TrainConfig) -> None:
    """The render settings model.ply will record, checked now rather than after training."""
    from dpges.render.model import settings_from_config
    from dpges.scene.params import SceneError

    try:
        settings_from_config(config_to_dict(rcfg)).validate("the training options")
    except SceneError as exc:
        raise TrainingError(str(exc)) from None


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
    """Turn the first Ctrl-C or SIGTERM into a flag so the loop can checkpoint; a second one
    aborts at once (KeyboardInterrupt / Terminated: the atomic writes leave no torn file)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.hit = False
        self.signum: int | None = None
        self._old: dict = {}

    def __enter__(self):
        from dpges.cli.errors import Terminated

        def handler(signum, frame):
            if self.hit:
                raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
            self.hit, self.signum = True, signum
            what = "SIGTERM" if signum == signal.SIGTERM else "interrupt"
            print(f"\ndpges: {what} received, saving a checkpoint (a second signal aborts at once)...",
                  file=sys.stderr, flush=True)

        for sig in self.SIGNALS:
            try:
                self._old[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread (e.g. tests)
                pass
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def train(cfg: TrainConfig, *, max_iterations: int | None = None, progress: bool = True) -> dict:
    """Run (or resume) the whole pipeline.  ``max_iterations`` stops after that many iterations in
    this call (counting all stages), leaving a checkpoint — used by tests to simulate a kill.

    Returns a summary dict (stage times, primitive counts, paths)."""
    out = Path(cfg.out)
    cfg.validate()
    if out.exists() and not out.is_dir():
        raise TrainingError(f"OUT {out} is a file, not a folder; choose a folder for the run")
    cfg = _load_config(cfg, out)
    with _threads(cfg):
        return _train(cfg, out, max_iterations, progress)


def _threads(cfg: TrainConfig):
    """``--threads`` (0: torch's count) for the whole run, restored after.  On the CPU with the
    compiled kernels they go to the kernels and torch's own ops get one
    (``kernels/_build.py::kernel_threads``), so the result does not depend on the number; with the
    reference (``--backend torch``, a GPU) torch gets them."""
    n = cfg.threads if cfg.threads > 0 else torch.get_num_threads()
    pre = cfg.resolve()
    kernels = pre.backend != "torch" and os.environ.get("DPGES_BACKEND") != "torch"
    if kernels and pick_device(pre.device).type == "cpu":
        return kernel_threads(n)
    return _torch_threads(n)


@contextlib.contextmanager
def _torch_threads(n: int):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _train(cfg: TrainConfig, out: Path, max_iterations: int | None, progress: bool) -> dict:
    from dpges.data.dataset import load_dataset
    from dpges.scene.ply import save_ply

    from dpges.atomic import check_writable, remove_stale_temps

    pre = cfg.resolve()
    _check_settings(pre)
    device = pick_device(pre.device)
    data = load_dataset(cfg.data, num_random_points=pre.init_points, seed=cfg.seed, **reader_options(cfg))
    _check_data_limits(data, cfg)
    rcfg = cfg.resolve(bounded=data.bounded)
    out.mkdir(parents=True, exist_ok=True)
    ckdir = out / "checkpoints"
    ckdir.mkdir(exist_ok=True)
    for folder in (out, ckdir):
        check_writable(folder)  # a read-only or full place fails now, not at the first checkpoint
        remove_stale_temps(folder)
    _check_dataset(out, data, resume=cfg.resume)
    if device.type == "cpu" and pre.backend != "torch":  # every check passed: the kernels will be used
        from dpges.kernels._build import prebuild

        prebuild(STAGE_KERNELS.get(pre.mode))  # side by side, while the run sets up
    saved = config_to_dict(rcfg)
    if not (out / "config.json").exists():
        atomic_write_json(out / "config.json", saved)
    else:
        # resumed from a moved copy of the same dataset (the fingerprint matched), or with a cache
        # elsewhere: record where they are now, so eval / render / the next --resume look there
        old = _read_json(out / "config.json")
        moved = {k: saved[k] for k in ("data", *PLACE_FIELDS) if k in saved and old.get(k) != saved[k]}
        if moved:
            atomic_write_json(out / "config.json", {**old, **moved})
    stages_path = out / "stages.json"
    stages_info = json.loads(stages_path.read_text()) if stages_path.exists() else {}
    names = _stage_names(rcfg)
    log = RunLog(out / "log.jsonl")
    if rcfg.reuse_stages is not None:
        from .reuse import adopt_stages

        for name in adopt_stages(rcfg, out, names, stages_info):
            log.write(stage=name, event="reused", source=str(rcfg.reuse_stages))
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
                    if name == "C":  # the hand-over: how much of stages A/B's quality survives into C
                        info["test_psnr_start"] = handover_psnr(stage, data)
                        log.write(stage=name, event="handover", test_psnr=info["test_psnr_start"])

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
                info["test_psnr"] = handover_psnr(stage, data)
                log.write(stage=name, event="test_psnr", test_psnr=info["test_psnr"])
                checkpoint()
                results[name] = stage.result()
                save_checkpoint(res_path, {"result": results[name]})
                info["done"] = True
                atomic_write_json(stages_path, stages_info)
                log.write(stage=name, event="stage_done", iterations=stage.iteration, seconds=info["seconds"])
    finally:
        log.close()
    last = names[-1]
    summary = {"out": str(out), "stages": stages_info, "finished": last in results}
    if last in results:
        model = final_model(rcfg, results[last], data)
        if model.num_surfels + model.num_gaussians == 0:
            raise TrainingError(f"training left no primitive in {out} (every surfel and Gaussian was pruned); "
                                "check the images and cameras, or train longer (--iters-a) with a larger --budget")
        save_ply(out / "model.ply", model)
        summary.update(n_surfels=model.num_surfels, n_gaussians=model.num_gaussians,
                       model_mb=(out / "model.ply").stat().st_size / 1e6)
    summary["interrupted"] = interrupted
    summary["signal"] = intr.signum
    return summary


#: test views of the hand-over check (the first ones of the dataset's test split)
HANDOVER_VIEWS = 20


def handover_psnr(stage, data, n: int = HANDOVER_VIEWS) -> float | None:
    """Mean test PSNR of ``stage``'s current state over the first ``n`` test views, each stage
    drawn by its own renderer (A: 2DGS, B: sorted 3DGS, C: DP-GES), clamped to [0, 1] as eval
    does; None without test views.  Recorded in stages.json at the end of every stage and at the
    start of stage C (``test_psnr`` / ``test_psnr_start``), so the stage where runs of different
    seeds or machines part ways is visible (METHOD.md §17)."""
    from .common import psnr_of

    views = data.test[:n]
    if not views:
        return None
    vals = [psnr_of(stage.preview(v.camera).clamp(0.0, 1.0), data.image(v).to(stage.device)) for v in views]
    return float(sum(min(v, 100.0) for v in vals) / len(vals))


def _stage_names(cfg: TrainConfig) -> list[str]:
    """The stages this run trains: the mode's (``STAGES``); base/ges-style Gaussians skip stage B."""
    names = list(STAGES[cfg.mode])
    if cfg.mode in ("full", "base", "ges"):
        names = ["A", "B", "C"] if cfg.gaussian_init == "mcmc" else ["A", "C"]
    return names


def final_model(cfg: TrainConfig, result, data):
    """The Model of the last stage's result: stage C's DP-GES model, or a baseline's one stage
    (3dgs: stage B's Gaussians; 2dgs: stage A's splats) with the render settings of its kind."""
    from dpges.scene.params import Model
    from dpges.scene.settings import RenderSettings

    if cfg.mode not in ("3dgs", "2dgs"):
        return result
    gaussians = result if cfg.mode == "3dgs" else result.splats
    bg = tuple(float(c) for c in data.background)
    return Model(gaussians=gaussians, settings=RenderSettings(kind=cfg.mode, background=bg))


def print_config(cfg: TrainConfig) -> int:
    """``--print-config``: the configuration a run of these options would save (with --resume: the
    run's own), as JSON; nothing is loaded beyond the layout of the dataset folder."""
    from dpges.data.dataset import detect_layout

    out = Path(cfg.out)
    if cfg.resume:
        cfg = _load_config(cfg, out)
    bounded = detect_layout(Path(cfg.data)) == "nerf_synthetic"
    rcfg = cfg.resolve(bounded=bounded)
    resolved = config_to_dict(rcfg)
    resolved["print_config"] = False
    print(json.dumps(resolved, indent=2))
    print(f"dpges train: mode {rcfg.mode} trains stage(s) {', '.join(_stage_names(rcfg))}; "
          f"{'bounded' if bounded else 'unbounded'} scene ({detect_layout(Path(cfg.data))} layout)", file=sys.stderr)
    return 0


#: images smaller than this (after --downscale) cannot be trained on meaningfully
MIN_IMAGE_SIDE = 8


def _check_data_limits(data, cfg: TrainConfig) -> None:
    """Limits that need the data: image sizes after --downscale, at least one training view."""
    from dpges.data.dataset import DatasetError

    if not data.train:
        raise DatasetError(f"{data.root}: the dataset has no training views")
    small = min(min(v.camera.width, v.camera.height) for v in data.views)
    if small < MIN_IMAGE_SIDE:
        raise DatasetError(f"--downscale {cfg.downscale} / --resolution {cfg.resolution} leave images of {small} px on "
                           f"their short side in {data.root} (at least {MIN_IMAGE_SIDE} needed); use a smaller "
                           f"--downscale or a larger --resolution width")


def run_train(cfg: TrainConfig) -> int:
    if cfg.print_config:
        return print_config(cfg)
    summary = train(cfg)  # errors reach dpges.cli.main, which prints them as one line
    if not summary["finished"]:
        print(f"dpges train: stopped; checkpoint saved in {Path(cfg.out) / 'checkpoints'}; continue with "
              f"`dpges train {cfg.data} {cfg.out} --resume`", file=sys.stderr)
        return 128 + int(summary.get("signal") or signal.SIGINT)
    st = summary["stages"]
    print(f"\ntrained {summary['out']}: {summary['n_surfels']} surfels + {summary['n_gaussians']} Gaussians, "
          f"model.ply {summary['model_mb']:.1f} MB; stage times: "
          + ", ".join(f"{k} {v['seconds']:.0f}s" for k, v in st.items()))
    print(f"evaluate with: dpges eval {summary['out']}")
    return 0
