"""End to end: a tiny synthetic scene through stages A, B, C; files, learning, resume, eval."""

from __future__ import annotations

import json

import pytest

from dpges.data.synth import SynthConfig, generate_scene
from dpges.train.config import TrainConfig
from dpges.train.pipeline import train

#: what the tiny run must reach on its own training-view renders in stage C (the untrained
#: initial render of this scene is ~10-12 dB)
MIN_FINAL_PSNR = 17.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e") / "scene"
    generate_scene(SynthConfig(out_dir=root, width=40, height=40, num_train=8, num_test=2, seed=1,
                               num_points=3000))
    return root


def _cfg(scene, out, **kw):
    return TrainConfig(data=scene, out=out, preset="tiny", iters_a=150, iters_b=150, iters_c=150, budget=3000,
                       threads=2, **kw)


def _log(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def full_run(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "full"
    summary = train(_cfg(scene, out), progress=False)
    return out, summary


def test_all_files_written_and_loss_falls(full_run):
    out, summary = full_run
    assert summary["finished"] and summary["n_surfels"] > 0 and summary["n_gaussians"] > 0
    for name in ("config.json", "log.jsonl", "stages.json", "model.ply", "checkpoints/stage_A_result.pt",
                 "checkpoints/stage_B_result.pt", "checkpoints/stage_C_result.pt"):
        assert (out / name).exists(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["iters_c"] == 150 and cfg["num_layers"] == 3 and cfg["colour"] == "sb"
    log = _log(out)
    for stage in ("A", "B", "C"):
        rows = [r for r in log if r.get("stage") == stage and "loss" in r]
        assert len(rows) >= 3, stage
        first = sum(r["loss"] for r in rows[:2]) / 2
        last = sum(r["loss"] for r in rows[-2:]) / 2
        assert last < first, (stage, first, last)
    c_rows = [r for r in log if r.get("stage") == "C" and "psnr" in r]
    assert sum(r["psnr"] for r in c_rows[-3:]) / 3 > MIN_FINAL_PSNR
    # densification stops at 80% of stage C, so nothing untrained reaches model.ply
    late = [r for r in log if r.get("stage") == "C" and r.get("iter", 0) > 0.8 * 150
            and ("gaussians_added" in r or "gaussians_split" in r)]
    assert not late, late
    st = json.loads((out / "stages.json").read_text())
    assert all(st[s]["done"] for s in "ABC")


def test_model_ply_loads_and_evaluates(full_run):
    from dpges.eval.evaluate import EvalConfig, evaluate
    from dpges.scene.ply import load_ply

    out, summary = full_run
    model = load_ply(out / "model.ply")
    assert model.num_surfels == summary["n_surfels"] and model.num_gaussians == summary["n_gaussians"]
    assert model.surfels.sb is not None and model.surfels.eps.gt(0).all()
    r = evaluate(EvalConfig(run_dir=out, lpips=False), progress=False)
    assert r["num_views"] == 2 and r["psnr"] > 12.0
    assert (out / "eval" / "metrics.json").exists() and any((out / "eval" / "renders").iterdir())


def test_refuses_to_overwrite_a_run(full_run, scene):
    from dpges.train.densify import TrainingError

    out, _ = full_run
    with pytest.raises(TrainingError, match="--resume"):
        train(_cfg(scene, out), progress=False)


def test_resume_after_kill(scene, tmp_path, full_run):
    """Stop after 230 iterations (inside stage B), resume: the saved configuration is reused as is,
    stage B continues where it stopped (nothing lost beyond the last checkpoint), the run finishes
    with a model as good as the uninterrupted one."""
    ref_out, ref = full_run
    out = tmp_path / "killed"
    s1 = train(_cfg(scene, out), max_iterations=230, progress=False)
    assert not s1["finished"] and (out / "checkpoints" / "stage_B.pt").exists()
    assert (out / "checkpoints" / "stage_A_result.pt").exists() and not (out / "model.ply").exists()
    cfg_before = (out / "config.json").read_bytes()
    # resume with only the positional arguments: everything else comes from config.json
    s2 = train(TrainConfig(data=scene, out=out, resume=True, threads=2), progress=False)
    assert s2["finished"] and (out / "model.ply").exists()
    assert (out / "config.json").read_bytes() == cfg_before
    resumed = [r for r in _log(out) if r.get("event") == "resumed"]
    assert [(r["stage"], r["iter"]) for r in resumed] == [("B", 80)]
    b_iters = [r["iter"] for r in _log(out) if r.get("stage") == "B" and "loss" in r]
    assert b_iters == sorted(set(b_iters)) and b_iters[-1] == 150  # stage B did not restart from 0
    assert abs(s2["n_gaussians"] - ref["n_gaussians"]) <= 0.2 * ref["n_gaussians"]


def test_thread_count_does_not_change_the_result(scene, tmp_path, full_run):
    """--threads 1 trains the same bits as --threads 2: torch's own ops run on one thread whatever
    --threads says and the kernels' results do not depend on their thread count
    (dpges.kernels._build.kernel_threads)."""
    ref_out, _ = full_run
    out = tmp_path / "one_thread"
    cfg = _cfg(scene, out)
    cfg.threads = 1
    assert train(cfg, progress=False)["finished"]
    from dpges.kernels import _build

    if "dpges_raster2dgs" not in _build._loaded:
        pytest.skip("the compiled kernels are unavailable: the reference runs on torch's threads")
    assert (out / "model.ply").read_bytes() == (ref_out / "model.ply").read_bytes()
