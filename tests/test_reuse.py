"""``--reuse-stages``: a variant takes over the stages whose options agree, and gets the result it
would have trained itself; the stage keys cover every option the stages read."""

from __future__ import annotations

import json

import pytest
import torch

from dpges.train.config import TrainConfig
from dpges.train.reuse import STAGE_READS, stage_key

SMALL = dict(preset="tiny", iters_a=250, iters_b=20, iters_c=20, budget=800, threads=1, checkpoint_every=1000)


class _Recorder:
    """A config proxy that records which options are read."""

    def __init__(self, cfg):
        object.__setattr__(self, "_cfg", cfg)
        object.__setattr__(self, "read", set())

    def __getattr__(self, name):
        self.read.add(name)
        return getattr(self._cfg, name)


@pytest.mark.parametrize("stage", ["A", "B"])
def test_stage_key_holds_every_option_the_stage_reads(tiny_scene, stage):
    from dpges.data.dataset import load_dataset
    from dpges.train.stage_a import StageA
    from dpges.train.stage_b import StageB, splat_points

    cfg = TrainConfig(data=tiny_scene, out=tiny_scene / "unused", geo=True, **SMALL).resolve(bounded=True)
    data = load_dataset(tiny_scene, num_random_points=cfg.init_points, seed=cfg.seed)
    a = StageA(cfg, data, "cpu")
    rec = _Recorder(cfg)
    from dpges.train.stage_a import PREFIX

    def some_surfels(stage):  # a few opaque splats, so result() runs its whole path
        with torch.no_grad():
            stage.store[f"{PREFIX}.opacity_raw"][:40] = 5.0

    if stage == "A":
        a = StageA(rec, data, "cpu")
        for _ in range(12):
            a.step()
        some_surfels(a)
        a.result()
    else:
        for _ in range(12):
            a.step()
        some_surfels(a)
        b = StageB(rec, data, torch.device("cpu"), points=splat_points(a.result()))
        for _ in range(5):
            b.step()
        b.result()
    runtime = {"backend", "mode"}  # mode: keyed by its effect (reuse._mode_effect)
    assert rec.read, "the proxy saw no option"
    assert rec.read - runtime <= set(STAGE_READS[stage]), rec.read - runtime - set(STAGE_READS[stage])


def test_keys_match_where_variants_share_stages(tmp_path):
    def key(stage, **kw):
        from dpges.configs import config_to_dict

        return stage_key(config_to_dict(TrainConfig(data=tmp_path, out=tmp_path, **kw).resolve(bounded=True)), stage)

    assert key("A") == key("A", mode="ges") == key("A", num_layers=2) == key("A", mode="base")
    assert key("B") == key("B", num_layers=4) == key("B", trans_grad=False) == key("B", lambda_s=0.0)
    assert key("A") != key("A", seed=1) and key("A") != key("A", geo=True) and key("A") != key("A", mode="2dgs")
    assert key("B") != key("B", mode="3dgs") and key("B") != key("B", colour="sh")


def test_variant_reusing_stages_equals_a_fresh_run(tiny_scene, tmp_path):
    from dpges.train.checkpoint import load_checkpoint
    from dpges.train.pipeline import train

    src, fresh, reused = tmp_path / "full", tmp_path / "l2_fresh", tmp_path / "l2_reused"
    train(TrainConfig(data=tiny_scene, out=src, **SMALL), progress=False)
    train(TrainConfig(data=tiny_scene, out=fresh, num_layers=2, **SMALL), progress=False)
    train(TrainConfig(data=tiny_scene, out=reused, num_layers=2, reuse_stages=src, **SMALL), progress=False)
    st = json.loads((reused / "stages.json").read_text())
    assert st["A"]["reused_from"] == str(src) and st["B"]["reused_from"] == str(src) and "reused_from" not in st["C"]
    a = load_checkpoint(fresh / "checkpoints" / "stage_C_result.pt")["result"]
    b = load_checkpoint(reused / "checkpoints" / "stage_C_result.pt")["result"]
    for x, y in ((a.gaussians.means, b.gaussians.means), (a.surfels.means, b.surfels.means),
                 (a.gaussians.sh, b.gaussians.sh)):
        assert torch.equal(x, y)
    # training is bit-identical across thread counts (METHOD.md §17): 2 threads give the 1-thread result
    two = tmp_path / "full_2threads"
    train(TrainConfig(data=tiny_scene, out=two, **{**SMALL, "threads": 2}), progress=False)
    c1 = load_checkpoint(src / "checkpoints" / "stage_C_result.pt")["result"]
    c2 = load_checkpoint(two / "checkpoints" / "stage_C_result.pt")["result"]
    assert torch.equal(c1.gaussians.means, c2.gaussians.means) and torch.equal(c1.surfels.sh, c2.surfels.sh)
    # a variant that changes stage A's options trains everything
    other = tmp_path / "seed1"
    train(TrainConfig(data=tiny_scene, out=other, seed=1, reuse_stages=src, **{**SMALL, "iters_c": 1}), progress=False)
    assert not any("reused_from" in v for v in json.loads((other / "stages.json").read_text()).values())
