"""Stage A (2DGS -> surfels): density control against hand-computed values, the schedule rule,
depth -> normal, training on a tiny rendered scene, exact resume and the 0.8 opacity split.

The scene is a 32x32 ``dpges synth`` render (headless OpenGL), 6 train views.  The tests run
single-threaded: on the shared 2-core machine torch's thread pool under contention is ~10x
slower than one thread for these tiny tensors.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import pytest
import torch

from dpges.data.dataset import load_dataset
from dpges.data.synth import SynthConfig, generate_scene
from dpges.kernels.projection import quat_to_rotmat
from dpges.train.checkpoint import load_checkpoint, save_checkpoint
from dpges.train.config import PRESETS, TrainConfig
from dpges.train.densify import TrainingError
from dpges.train.densify_2dgs import DensifyStats, densify_and_prune, reset_opacity
from dpges.train.optim import ParamStore
from dpges.kernels.geometry import depth_to_normal
from dpges.train.stage_a import StageA, StageASchedule


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("stage_a") / "scene"
    generate_scene(SynthConfig(out_dir=out, width=32, height=32, num_train=6, num_test=2, seed=0, num_points=400))
    return out


def make_cfg(root: Path, tmp: Path, **kw) -> TrainConfig:
    base = dict(data=root, out=tmp, preset="tiny", iters_a=100, densify_until_a=75, backend="auto", seed=0)
    base.update(kw)
    return TrainConfig(**base).resolve(True)


# ------------------------------------------------------------------ density control units
def _store(means, log_scales, opacity, quats=None) -> ParamStore:
    n = means.shape[0]
    if quats is None:
        quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1)
    params = {
        "a.means": means, "a.quats": quats, "a.log_scales": log_scales,
        "a.opacity_raw": torch.tensor([logit(o) for o in opacity]),
        "a.sh_dc": torch.arange(n * 3, dtype=torch.float32).reshape(n, 1, 3),
        "a.sh_rest": torch.zeros(n, 3, 3),
    }
    return ParamStore(params, {k: 1e-3 for k in params})


def _adam_step(store: ParamStore) -> None:
    """One step with a known gradient so that every row has non-zero moments."""
    loss = sum((t * (1.0 + torch.arange(t.numel()).reshape(t.shape))).sum() for t in store.tensors.values())
    loss.backward()
    store.step()
    store.zero_grad()


def _four_splats():
    # extent 10 -> percent_dense * extent = 0.1.
    means = torch.tensor([[0.0, 0, 0], [1.0, 2.0, 3.0], [5.0, 0, 0], [0, 5.0, 0]])
    ls = torch.log(torch.tensor([[0.05, 0.02], [0.5, 0.25], [0.05, 0.05], [0.05, 0.05]]))
    # Splat 1 is rotated 90 degrees about x: its plane is x-z, its normal is -y / +y.
    c = math.cos(math.pi / 4)
    quats = torch.tensor([[1.0, 0, 0, 0], [c, c, 0, 0], [1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    store = _store(means, ls, [0.5, 0.6, 0.7, 0.01], quats)
    stats = DensifyStats.zeros(4)
    # iteration 1: |g| = 5e-4, 2.4e-4, 3e-4, 1e-3, all visible.
    stats.add(torch.tensor([[3e-4, 4e-4], [2.4e-4, 0.0], [0.0, 3e-4], [1e-3, 0.0]]),
              torch.tensor([True, True, True, True]), torch.tensor([[3.0, 2.0], [9.0, 4.0], [1.0, 1.0], [1.0, 1.0]]))
    # iteration 2: zero gradient, splat 1 not visible.
    stats.add(torch.zeros(4, 2), torch.tensor([True, False, True, True]),
              torch.tensor([[5.0, 1.0], [0, 0], [0, 0], [0, 0]]))
    return store, stats


def test_stats_mean_gradient_and_radii():
    _, stats = _four_splats()
    # means: 5e-4/2, 2.4e-4/1, 3e-4/2, 1e-3/2
    assert torch.allclose(stats.mean_grad(), torch.tensor([2.5e-4, 2.4e-4, 1.5e-4, 5e-4]), rtol=1e-5)
    assert stats.denom.tolist() == [2.0, 1.0, 2.0, 2.0]
    assert stats.max_radii.tolist() == [5.0, 9.0, 1.0, 1.0]
    never = DensifyStats.zeros(2)
    never.add(torch.ones(2, 2), torch.tensor([False, False]), torch.ones(2))
    assert never.mean_grad().tolist() == [0.0, 0.0]


def test_clone_split_prune_hand_values():
    store, stats = _four_splats()
    _adam_step(store)
    old = {k: v.detach().clone() for k, v in store.prefix("a").items()}
    old_m = {k: store.optimizer.state[store[f"a.{k}"]]["exp_avg"].clone() for k in old}
    seed = 123
    new_stats, counts = densify_and_prune(store, stats, extent=10.0, generator=torch.Generator().manual_seed(seed))
    # splat 0: mean grad 2.5e-4 >= 2e-4 and max scale 0.05 <= 0.1 -> clone.
    # splat 1: 2.4e-4 >= 2e-4 and 0.5 > 0.1 -> split.  splat 2: 1.5e-4 -> kept as is.
    # splat 3: grad 5e-4 but max scale 0.05 -> cloned, then both copies pruned (opacity 0.01 < 0.05).
    assert counts == {"cloned": 2, "split": 1, "pruned": 2, "n": 5}
    f = store.prefix("a")
    assert f["means"].shape == (5, 3)
    # Order: kept originals (0, 2), clone of 0, the two children of 1.
    assert torch.equal(f["means"][0], old["means"][0])
    assert torch.equal(f["means"][1], old["means"][2])
    assert torch.equal(f["means"][2], old["means"][0])
    assert torch.equal(f["sh_dc"][2], old["sh_dc"][0])
    # Children: scales / 1.6; rotation, opacity, colour of the parent.
    s_par = torch.exp(old["log_scales"][1])  # ~(0.5, 0.25) after the Adam step
    for c in (3, 4):
        assert torch.allclose(torch.exp(f["log_scales"][c]), s_par / 1.6)
        assert torch.equal(f["quats"][c], old["quats"][1])
        assert torch.equal(f["opacity_raw"][c], old["opacity_raw"][1])
        assert torch.equal(f["sh_dc"][c], old["sh_dc"][1])
    # Children positions: p + z_u s_u t_u + z_v s_v t_v with the generator's draws; none along the normal.
    z = torch.randn((2, 3), generator=torch.Generator().manual_seed(seed))
    R = quat_to_rotmat(old["quats"][1:2])[0]
    p = old["means"][1]
    for k, c in enumerate((3, 4)):
        expect = p + z[k, 0] * s_par[0] * R[:, 0] + z[k, 1] * s_par[1] * R[:, 1]
        assert torch.allclose(f["means"][c], expect, atol=1e-6)
        assert abs(float((f["means"][c] - p).detach() @ R[:, 2])) < 1e-6
    assert not torch.equal(f["means"][3], f["means"][4])
    # Optimiser state: every moment has the shape of its tensor; kept rows keep theirs, new rows are 0.
    for name, t in store.tensors.items():
        st = store.optimizer.state[t]
        assert st["exp_avg"].shape == t.shape and st["exp_avg_sq"].shape == t.shape
        field = name.split(".")[1]
        assert torch.equal(st["exp_avg"][0], old_m[field][0])
        assert torch.equal(st["exp_avg"][1], old_m[field][2])
        assert bool((st["exp_avg"][2:] == 0).all())
    assert len(new_stats) == 5 and float(new_stats.denom.sum()) == 0.0


def test_densify_cap_keeps_largest_gradients():
    store, stats = _four_splats()
    # cap 5 with 4 splats: room for one more -> only splat 3 (largest mean grad 5e-4) is cloned.
    _, counts = densify_and_prune(store, stats, extent=10.0, cap=5, min_opacity=0.0)
    assert counts == {"cloned": 1, "split": 0, "pruned": 0, "n": 5}
    assert torch.equal(store["a.means"][4], store["a.means"][3])
    store, stats = _four_splats()
    _, counts = densify_and_prune(store, stats, extent=10.0, cap=4, min_opacity=0.0)
    assert counts["cloned"] == 0 and counts["split"] == 0 and store["a.means"].shape[0] == 4


def test_prune_big_points_and_all_pruned_error():
    store, stats = _four_splats()
    # extent 4: splat 1 has max scale 0.5 > 0.1 * 4; with grad threshold 1 nothing densifies.
    _, counts = densify_and_prune(store, stats, extent=4.0, grad_threshold=1.0, prune_big=True)
    assert counts == {"cloned": 0, "split": 0, "pruned": 2, "n": 2}  # splat 1 (big) and splat 3 (opacity)
    assert torch.equal(store["a.means"], torch.tensor([[0.0, 0, 0], [5.0, 0, 0]]))
    # Screen-size test: max_radii 5, 9, 1, 1 -> > 4 px prunes splats 0 and 1 (and 3 by opacity).
    store, stats = _four_splats()
    _, counts = densify_and_prune(store, stats, extent=100.0, grad_threshold=1.0, prune_big=True, max_screen_size=4.0)
    assert counts["n"] == 1 and torch.equal(store["a.means"], torch.tensor([[5.0, 0, 0]]))
    store, stats = _four_splats()
    with pytest.raises(TrainingError, match="remove all"):
        densify_and_prune(store, stats, extent=10.0, grad_threshold=1.0, min_opacity=0.99)


def test_reset_opacity_min_and_moments():
    store = _store(torch.zeros(3, 3), torch.zeros(3, 2), [0.5, 0.005, 0.9])
    _adam_step(store)
    t = store["a.opacity_raw"]
    t.grad = torch.ones_like(t)
    before = torch.sigmoid(t.detach()).clone()
    reset_opacity(store)
    t = store["a.opacity_raw"]
    assert torch.allclose(torch.sigmoid(t), torch.minimum(before, torch.tensor(0.01)), rtol=1e-5)
    assert math.isclose(float(t[0].detach()), logit(0.01), rel_tol=1e-5)
    st = store.optimizer.state[t]
    assert float(st["exp_avg"].abs().sum()) == 0.0 and float(st["exp_avg_sq"].abs().sum()) == 0.0
    assert t.grad is None
    # Other fields keep their moments.
    assert float(store.optimizer.state[store["a.means"]]["exp_avg"].abs().sum()) > 0


# ------------------------------------------------------------------ schedule and geometry
def test_schedule_rule(tmp_path):
    paper = StageASchedule.from_config(TrainConfig(data=tmp_path, out=tmp_path, preset="paper").resolve(True))
    assert (paper.densify_from, paper.densify_interval, paper.reset_interval, paper.sh_interval,
            paper.normal_from, paper.xyz_lr_steps, paper.densify_until) == (500, 100, 3000, 1000, 7000, 30000, 15000)
    assert not paper.densify_at(500, False) and paper.densify_at(600, False) and not paper.densify_at(15000, False)
    # White background: reset at 500, so 600 (100 later) still densifies; 3000 and 3100 too (reset after densify).
    assert paper.densify_at(600, True) and paper.densify_at(3000, True) and paper.densify_at(3100, True)
    assert paper.last_reset_before(3000, True) == 500 and paper.last_reset_before(3001, True) == 3000
    assert paper.last_reset_before(19000, False) == 12000 and paper.last_reset_before(500, False) is None
    assert paper.reset_at(3000, False) and paper.reset_at(12000, False) and not paper.reset_at(15000, False)
    assert paper.reset_at(500, True) and not paper.reset_at(500, False)
    assert paper.sh_degree_at(999, 3) == 0 and paper.sh_degree_at(2000, 3) == 2 and paper.sh_degree_at(9000, 3) == 3
    preset = StageASchedule.from_config(TrainConfig(data=tmp_path, out=tmp_path, preset="cpu").resolve(True))
    assert (preset.densify_from, preset.reset_interval, preset.xyz_lr_steps, preset.densify_until) == tuple(
        round(v * PRESETS["cpu"]["iters_a"] / 20000) for v in (500, 3000, 30000)) + (PRESETS["cpu"]["densify_until_a"],)
    # a short schedule: every interval scales with iters_a / 20000
    cpu = StageASchedule.from_config(TrainConfig(data=tmp_path, out=tmp_path, preset="cpu", iters_a=2000,
                                                 densify_until_a=1500).resolve(True))
    assert (cpu.densify_from, cpu.densify_interval, cpu.reset_interval, cpu.sh_interval, cpu.normal_from,
            cpu.xyz_lr_steps) == (50, 10, 300, 100, 700, 3000)
    assert cpu.reset_at(1200, False) and not cpu.reset_at(1500, False)  # 1500 >= densify_until
    # Guard: no densify within 100 iterations after a reset (white: at 50, then at 300, 600, ...).
    assert not cpu.densify_at(60, True) and cpu.densify_at(60, False) and cpu.densify_at(150, True)
    assert cpu.densify_at(300, True) and not cpu.densify_at(310, True) and not cpu.densify_at(390, True)
    assert cpu.densify_at(400, True)
    # tiny: no reset the opacities could not recover from (within 200 iterations of the end).
    tiny = StageASchedule.from_config(TrainConfig(data=tmp_path, out=tmp_path, preset="tiny").resolve(True))
    assert tiny.total == 400 and tiny.reset_interval == 60
    assert not any(tiny.reset_at(i, True) for i in range(tiny.total - 200, tiny.total + 1))


def test_depth_to_normal_tilted_plane():
    # The operator stage A's normal loss uses must face the camera, like the rendered normals.
    h = w = 12
    K = torch.tensor([[20.0, 0, 6.0], [0, 22.0, 5.5], [0, 0, 1]])
    n_cam = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, -1.0]), dim=0)  # faces the camera
    d = -2.0  # plane n . X = d, in front of the camera (X = z r with r_z = 1)
    jj = torch.arange(w) + 0.5
    ii = torch.arange(h) + 0.5
    rx = (jj[None, :] - K[0, 2]) / K[0, 0]
    ry = (ii[:, None] - K[1, 2]) / K[1, 1]
    depth = d / (n_cam[0] * rx + n_cam[1] * ry + n_cam[2])
    assert bool((depth > 0).all())
    ang = 0.7
    R = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
    V = torch.eye(4)
    V[:3, :3] = R
    V[:3, 3] = torch.tensor([0.5, -1.0, 3.0])
    nrm = depth_to_normal(depth, V, K)
    expect = R.T @ n_cam  # world normal, towards the camera
    inner = nrm[1:-1, 1:-1].reshape(-1, 3)
    assert torch.allclose(inner, expect.expand_as(inner), atol=1e-4)
    assert float(nrm[0].abs().sum() + nrm[:, -1].abs().sum()) == 0.0


# ------------------------------------------------------------------ training
def _all_view_loss(stage: StageA) -> float:
    from dpges.train.losses import rgb_loss

    with torch.no_grad():
        return sum(float(rgb_loss(stage.render(i)[0].color, stage.data.image(v)))
                   for i, v in enumerate(stage.data.train)) / len(stage.data.train)


def test_loss_falls_and_splats_densify(scene, tmp_path):
    data = load_dataset(scene)
    stage = StageA(make_cfg(scene, tmp_path), data, torch.device("cpu"))
    n0 = stage.num_splats
    before = _all_view_loss(stage)
    densified = 0
    for _ in range(100):
        info = stage.step()
        assert math.isfinite(info["loss"]) and math.isfinite(info["psnr"])
        densified += info.get("cloned", 0) + info.get("split", 0)
    after = _all_view_loss(stage)
    assert stage.iteration == 100
    print(f"all-view loss {before:.4f} -> {after:.4f}")
    assert after < 0.6 * before, (before, after)
    assert densified > 0 and stage.num_splats != n0
    assert stage.num_splats <= stage.cfg.cap_a
    assert info["n_splats"] == stage.num_splats == len(stage.stats)


def _params(stage: StageA) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in stage.store.tensors.items()}


def test_resume_is_bit_exact(scene, tmp_path):
    data = load_dataset(scene)
    cfg = make_cfg(scene, tmp_path, iters_a=60, densify_until_a=45)
    a = StageA(cfg, data, torch.device("cpu"))
    for _ in range(10):
        a.step()
    save_checkpoint(tmp_path / "a.pt", {"stage": a.state_dict()})
    mem = a.state_dict()
    for _ in range(10):
        a.step()
    b = StageA(cfg, data, torch.device("cpu"))
    b.load_state_dict(load_checkpoint(tmp_path / "a.pt")["stage"])
    assert b.iteration == 10
    for _ in range(10):
        b.step()
    c = StageA(cfg, data, torch.device("cpu"))
    c.load_state_dict(mem)  # the in-memory snapshot was not changed by a's further steps
    for _ in range(10):
        c.step()
    pa, pb, pc = _params(a), _params(b), _params(c)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
        assert torch.equal(pa[k], pc[k]), k
    for t_a, t_b in zip(a.store.tensors.values(), b.store.tensors.values()):
        sa, sb = a.store.optimizer.state[t_a], b.store.optimizer.state[t_b]
        assert torch.equal(sa["exp_avg"], sb["exp_avg"]) and torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])
    assert torch.equal(a.stats.grad_accum, b.stats.grad_accum)


def test_result_split_by_opacity(scene, tmp_path):
    data = load_dataset(scene)
    stage = StageA(make_cfg(scene, tmp_path, geo=True), data, torch.device("cpu"))
    n = stage.num_splats
    ops = torch.full((n,), logit(0.5))
    ops[::3] = logit(0.9)
    ops[1] = logit(0.75)
    with torch.no_grad():
        stage.store["a.opacity_raw"].copy_(ops)
    res = stage.result()
    surf = torch.sigmoid(ops) > 0.8
    f = stage.store.prefix("a")
    assert len(res.surfels) == int(surf.sum()) == len(range(0, n, 3))
    assert len(res.leftovers) == n - len(res.surfels)
    assert torch.equal(res.surfels.means, f["means"][surf].detach())
    assert torch.equal(res.surfels.log_scales, f["log_scales"][surf].detach())
    assert torch.equal(res.surfels.sh[:, 0], f["sh_dc"][surf, 0].detach())
    assert res.surfels.sh.shape[1] == (stage.max_sh + 1) ** 2
    assert float(res.surfels.eps.abs().sum()) == 0.0
    res.surfels.validate()
    res.leftovers.validate()
    # Leftover 1 (opacity 0.75): 3D scale = (s_u, s_v, 0.1 (s_u + s_v) / 2), opacity kept.
    su, sv = torch.exp(f["log_scales"][1].detach())
    i1 = int((~surf)[:2].sum()) - 1
    assert torch.allclose(res.leftovers.scales()[i1], torch.stack([su, sv, 0.05 * (su + sv)]))
    assert math.isclose(float(res.leftovers.opacities()[i1]), 0.75, rel_tol=1e-5)
    # Reference maps for L_geo: one per training view, CPU, unit normals or 0.
    assert sorted(res.depth_ref) == sorted(v.index for v in data.train)
    d0, n0 = res.depth_ref[data.train[0].index], res.normal_ref[data.train[0].index]
    assert d0.device.type == "cpu" and d0.shape == (32, 32) and n0.shape == (32, 32, 3)
    norms = n0.norm(dim=-1)
    assert bool(((norms - 1).abs() < 1e-4).logical_or(norms == 0).all())
    assert bool((d0 > 0).any())


def test_result_without_surfels_raises_and_few_warn(scene, tmp_path):
    data = load_dataset(scene)
    stage = StageA(make_cfg(scene, tmp_path), data, torch.device("cpu"))
    with torch.no_grad():
        stage.store["a.opacity_raw"].fill_(logit(0.1))
    stage._result = None
    with pytest.raises(TrainingError, match="iters-a"):
        stage.result()
    with torch.no_grad():
        stage.store["a.opacity_raw"][0] = logit(0.95)
    stage._result = None
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = stage.result()
    assert len(res.surfels) == 1 and res.depth_ref is None
    assert any("become surfels" in str(w.message) for w in rec)
