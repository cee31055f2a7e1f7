"""``dpges bench train-profile``: the split of an iteration's time, and that timing changes nothing."""

from __future__ import annotations

import json

import torch

from dpges.bench.train_profile import PARTS, _Clock, _targets, instrumented
from dpges.cli import main


def test_profile_splits_every_stage_and_restores_the_functions(tiny_scene, tiny_full_run, tmp_path):
    before = [(o, n, o.__dict__.get(n, getattr(o, n))) for o, n, _ in _targets()]
    out = tmp_path / "p.json"
    assert main(["bench", "train-profile", str(tiny_scene), "--run", str(tiny_full_run), "--preset", "tiny",
                 "--iters", "3", "--warmup", "1", "--threads", "1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    for st in ("A", "B", "C"):
        r = doc["stages"][st]["1"]
        m = r["median_ms"]
        assert set(PARTS) <= set(m) and m["total"] > 0
        assert m["kernels_fwd"] > 0 and m["kernels_bwd"] > 0 and m["optimizer"] > 0 and m["losses"] > 0
        assert r["peak_rss_mb"] > 0 and r["primitives"]
        assert r["start"].startswith(f"stage_{st}.pt at iteration ")
        k = r["kernels_median_ms"]  # each kernel's own line; together they are the kernel parts
        assert k and all(v >= 0 for v in k.values()) and any(n.endswith(".backward") for n in k)
        assert sum(v for n, v in k.items() if n.endswith(".forward")) <= 1.5 * m["kernels_fwd"] + 0.5
    assert [(o, n, o.__dict__.get(n, getattr(o, n))) for o, n, _ in _targets()] == before
    assert torch.Tensor.backward.__name__ == "backward" and not hasattr(torch.Tensor.backward, "__wrapped__")


def test_a_stage_starts_from_the_runs_own_checkpoint(tiny_scene, tiny_full_run, tmp_path):
    """Stage C is profiled with the primitives it ends with, not those stage B hands it."""
    from dpges.train.checkpoint import load_checkpoint

    final = load_checkpoint(tiny_full_run / "checkpoints" / "stage_C.pt")["state"]
    handed = load_checkpoint(tiny_full_run / "checkpoints" / "stage_B_result.pt")["result"]
    out = tmp_path / "p.json"
    assert main(["bench", "train-profile", str(tiny_scene), "--run", str(tiny_full_run), "--preset", "tiny",
                 "--stages", "C", "--iters", "1", "--warmup", "0", "--threads", "1", "--out", str(out)]) == 0
    prims = json.loads(out.read_text())["stages"]["C"]["1"]["primitives"]
    tensors = final["store"]["tensors"]
    assert prims == {"gaussians": int(tensors["g.means"].shape[0]), "surfels": int(tensors["s.means"].shape[0])}
    assert prims["gaussians"] != len(handed)


def test_instrumented_steps_give_the_same_parameters(tiny_scene, tiny_full_run):
    from dpges.data.dataset import load_dataset
    from dpges.train.checkpoint import load_checkpoint
    from dpges.train.config import TrainConfig
    from dpges.train.pipeline import _make_stage

    cfg = TrainConfig(**{**json.loads((tiny_full_run / "config.json").read_text()), "data": tiny_scene,
                         "out": tiny_full_run})
    data = load_dataset(tiny_scene, num_random_points=cfg.init_points, seed=cfg.seed)
    res = {k: load_checkpoint(tiny_full_run / "checkpoints" / f"stage_{k}_result.pt")["result"] for k in "AB"}
    plain, timed = (_make_stage("C", cfg, data, torch.device("cpu"), res) for _ in range(2))
    for _ in range(3):
        plain.step()
    with instrumented(_Clock()):
        for _ in range(3):
            timed.step()
    for k, v in plain.store.tensors.items():
        assert torch.equal(v, timed.store.tensors[k]), k


def test_a_run_of_another_preset_is_refused_by_name(tiny_scene, tiny_full_run, tmp_path, capsys):
    """--run must have been trained with the profiled --preset (here tiny, not the default cpu)."""
    rc = main(["bench", "train-profile", str(tiny_scene), "--run", str(tiny_full_run), "--iters", "1",
               "--out", str(tmp_path / "p.json")])
    assert rc != 0 and not (tmp_path / "p.json").exists()
    assert "--preset tiny" in capsys.readouterr().err
