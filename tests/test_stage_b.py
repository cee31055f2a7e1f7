"""Stage B (Gaussian-kernel MCMC): the MCMC ops against hand-computed values, and the stage
(loss falls, exact resume).  Uses a tiny synthetic scene rendered at 32x32."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dpges.train.checkpoint import load_checkpoint, save_checkpoint
from dpges.train.config import TrainConfig
from dpges.train.mcmc import (N_MAX, grow, noise_gate, position_noise, relocate_dead,
                              relocation_update)
from dpges.train.optim import ParamStore
from dpges.train.stage_b import StageB, init_log_scales, mcmc_schedule


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------

def _store(opacities, *, scales=None, seed=0):
    """A 'g.' store with N Gaussians of the given activated opacities and distinct means."""
    o = torch.as_tensor(opacities, dtype=torch.float32)
    n = o.shape[0]
    g = torch.Generator().manual_seed(seed)
    if scales is None:
        scales = torch.rand((n, 3), generator=g) * 0.1 + 0.01
    quats = torch.randn((n, 4), generator=g)
    t = {
        "g.means": torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 3) + 0.25,
        "g.quats": quats,
        "g.log_scales": torch.log(torch.as_tensor(scales, dtype=torch.float32)),
        "g.opacity_raw": torch.logit(o),
        "g.sh_dc": torch.randn((n, 1, 3), generator=g),
        "g.sb": torch.randn((n, 2, 6), generator=g),
    }
    lrs = {k: 1e-2 for k in t}
    return ParamStore(t, lrs)


def _fill_moments(store: ParamStore) -> None:
    """One Adam step with gradient 1 everywhere, so every row has non-zero moments."""
    for v in store.tensors.values():
        v.grad = torch.ones_like(v)
    store.step()
    store.zero_grad()


def _moments(store: ParamStore, name: str) -> torch.Tensor:
    return store.optimizer.state[store[name]]["exp_avg"]


def _paper_denominator(o_new: float, n: int) -> float:
    """3DGS-MCMC's double sum, written as in the paper (independent of the closed form)."""
    total = 0.0
    for i in range(1, n + 1):
        for k in range(i):
            total += math.comb(i - 1, k) * (-1) ** k * o_new ** (k + 1) / math.sqrt(k + 1)
    return total


# ------------------------------------------------------------------------------------------
# relocation_update (3DGS-MCMC opacity/scale formula)
# ------------------------------------------------------------------------------------------

def test_relocation_update_hand_computed():
    o = torch.tensor([0.75, 0.875, 0.3])
    s = torch.tensor([[1.0, 2.0, 4.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    n = torch.tensor([2, 3, 1])
    o_new, s_new = relocation_update(o, s, n)
    # N = 2, o = 0.75: o' = 1 - sqrt(0.25) = 0.5; D = 2 o' - o'^2/sqrt(2); s' = o/D s
    d2 = 2 * 0.5 - 0.25 / math.sqrt(2)
    # N = 3, o = 0.875: o' = 1 - 0.125^(1/3) = 0.5; D = 3 o' - 3 o'^2/sqrt(2) + o'^3/sqrt(3)
    d3 = 1.5 - 0.75 / math.sqrt(2) + 0.125 / math.sqrt(3)
    torch.testing.assert_close(o_new, torch.tensor([0.5, 0.5, 0.3]), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(s_new[0], torch.tensor([1.0, 2.0, 4.0]) * (0.75 / d2), rtol=1e-6, atol=0)
    torch.testing.assert_close(s_new[1], torch.full((3,), 0.875 / d3), rtol=1e-6, atol=0)
    torch.testing.assert_close(s_new[2], s[2], rtol=1e-6, atol=0)  # N = 1: unchanged
    assert 0.9 < 0.75 / d2 < 0.92  # 0.9111


@pytest.mark.parametrize("n", [2, 5, 17, 40, N_MAX])
def test_relocation_update_matches_paper_double_sum(n):
    o = torch.tensor([0.02, 0.4, 0.9, 0.999], dtype=torch.float64)
    o_new, s_new = relocation_update(o, torch.ones((4, 3), dtype=torch.float64), torch.full((4,), n))
    for i in range(4):
        on = 1 - (1 - float(o[i])) ** (1 / n)
        assert float(o_new[i]) == pytest.approx(on, rel=1e-12)
        assert float(s_new[i, 0]) == pytest.approx(float(o[i]) / _paper_denominator(on, n), rel=1e-8)
    # N identical Gaussians of opacity o' composite to the old opacity: 1 - (1 - o')^N = o.
    torch.testing.assert_close(1 - (1 - o_new) ** n, o, rtol=1e-12, atol=1e-12)


def test_relocation_update_clamps_ratio():
    o = torch.tensor([0.5, 0.5])
    o_new, _ = relocation_update(o, torch.ones(2, 3), torch.tensor([N_MAX, 500]))
    assert float(o_new[0]) == float(o_new[1])


# ------------------------------------------------------------------------------------------
# relocation of dead Gaussians
# ------------------------------------------------------------------------------------------

def test_relocate_moves_dead_rows_onto_the_single_live_row():
    store = _store([0.001, 0.9, 0.004, 0.002, 0.005])  # rows 0, 2, 3, 4 dead (<= 0.005)
    _fill_moments(store)
    before = {k: v.detach().clone() for k, v in store.tensors.items()}
    m_before = _moments(store, "g.means").clone()
    n = relocate_dead(store, generator=torch.Generator().manual_seed(0))
    assert n == 4 and store["g.means"].shape[0] == 5
    # The live row 1 becomes N = 5 Gaussians: o' = 1 - (1 - o)^(1/5), s' = o/D s
    # (o ~ 0.9: the Adam step of _fill_moments moved it a little).
    o = float(torch.sigmoid(before["g.opacity_raw"][1]))
    assert o == pytest.approx(0.9, abs=2e-3)
    o_new = 1 - (1 - o) ** (1 / 5)
    scale = o / _paper_denominator(o_new, 5)
    op = torch.sigmoid(store["g.opacity_raw"])
    torch.testing.assert_close(op, torch.full((5,), o_new), rtol=1e-5, atol=0)
    torch.testing.assert_close(torch.exp(store["g.log_scales"]),
                               (torch.exp(before["g.log_scales"][1]) * scale).expand(5, 3), rtol=1e-5, atol=0)
    for k in ("g.means", "g.quats", "g.sh_dc", "g.sb"):
        torch.testing.assert_close(store[k], before[k][1:2].expand_as(before[k]), rtol=0, atol=0)
    # every row was touched (source + destinations): all moments reset
    assert bool((_moments(store, "g.means") == 0).all()) and bool((m_before != 0).all())


def test_relocate_samples_proportional_to_opacity_and_keeps_untouched_rows():
    n_dead = 6000
    o = [0.2, 0.6] + [0.001] * n_dead + [0.3]
    store = _store(o)
    _fill_moments(store)
    o1_before = float(torch.sigmoid(store["g.opacity_raw"][1].detach()))
    relocate_dead(store, generator=torch.Generator().manual_seed(1))
    means = store["g.means"].detach()
    # a copy is bit-identical to its source row (the Adam step moved the means off 0.25 + i)
    src0, src1, src2 = (int((means == means[r]).all(1).sum()) - 1 for r in (0, 1, 2 + n_dead))
    assert src0 + src1 + src2 == n_dead
    # expected fractions 0.2 : 0.6 : 0.3 of 1.1; 6000 draws -> std of a count ~ 35
    assert abs(src0 - n_dead * 0.2 / 1.1) < 200
    assert abs(src1 - n_dead * 0.6 / 1.1) < 200
    assert abs(src2 - n_dead * 0.3 / 1.1) < 200
    # opacity of source 1 after being split into src1 + 1 (ratio clamped to N_MAX)
    o1 = float(torch.sigmoid(store["g.opacity_raw"][1].detach()))
    assert o1 == pytest.approx(1 - (1 - o1_before) ** (1 / N_MAX), rel=1e-5)


def test_relocate_resets_moments_only_of_touched_rows():
    store = _store([0.5, 0.001, 0.7, 0.8, 0.001, 0.6])
    _fill_moments(store)
    m_before = _moments(store, "g.sb").clone()
    relocate_dead(store, generator=torch.Generator().manual_seed(3))
    means = store["g.means"][:, 0].detach()
    sources = {int(round(float(means[i]) - 0.25)) for i in (1, 4)}
    touched = sources | {1, 4}
    m = _moments(store, "g.sb")
    for row in range(6):
        if row in touched:
            assert bool((m[row] == 0).all()), row
        else:
            torch.testing.assert_close(m[row], m_before[row], rtol=0, atol=0)
    assert len(touched) < 6  # something stayed untouched (otherwise the test proves nothing)


def test_relocate_nothing_dead_is_a_no_op_and_all_dead_raises():
    store = _store([0.5, 0.6])
    before = store["g.opacity_raw"].detach().clone()
    assert relocate_dead(store, generator=torch.Generator()) == 0
    assert torch.equal(store["g.opacity_raw"], before)
    from dpges.train.densify import TrainingError

    with pytest.raises(TrainingError, match="all 2 Gaussians"):
        relocate_dead(_store([0.001, 0.002]), generator=torch.Generator())


# ------------------------------------------------------------------------------------------
# growth
# ------------------------------------------------------------------------------------------

def test_grow_adds_five_percent_up_to_the_cap():
    store = _store(torch.linspace(0.1, 0.9, 100))
    _fill_moments(store)
    m_before = _moments(store, "g.quats").clone()
    before = {k: v.detach().clone() for k, v in store.tensors.items()}
    assert grow(store, cap=1000, generator=torch.Generator().manual_seed(0)) == 5
    assert store["g.means"].shape[0] == 105
    # copies are rows of the (updated) sources; their moments start at zero
    new_src = [int(round(float(x) - 0.25)) for x in store["g.means"][100:, 0].detach()]
    for j, s in enumerate(new_src):
        for k in store.tensors:
            torch.testing.assert_close(store[k][100 + j], store[k][s], rtol=0, atol=0)
    m = _moments(store, "g.quats")
    assert bool((m[100:] == 0).all())
    for row in range(100):
        if row in new_src:
            assert bool((m[row] == 0).all())
            n = new_src.count(row) + 1
            o = float(torch.sigmoid(before["g.opacity_raw"][row]))
            assert float(torch.sigmoid(store["g.opacity_raw"][row].detach())) == pytest.approx(1 - (1 - o) ** (1 / n), rel=1e-5)
        else:
            torch.testing.assert_close(m[row], m_before[row], rtol=0, atol=0)
            assert torch.equal(store["g.opacity_raw"][row], before["g.opacity_raw"][row])
    # the cap is respected
    assert grow(store, cap=107, generator=torch.Generator().manual_seed(1)) == 2
    assert store["g.means"].shape[0] == 107
    assert grow(store, cap=107, generator=torch.Generator().manual_seed(1)) == 0
    assert grow(store, cap=50, generator=torch.Generator().manual_seed(1)) == 0
    assert store["g.means"].shape[0] == 107


# ------------------------------------------------------------------------------------------
# position noise
# ------------------------------------------------------------------------------------------

def test_noise_gate_values():
    g = noise_gate(torch.tensor([0.0, 0.005, 0.5, 1.0]))
    torch.testing.assert_close(g, torch.tensor([1.0, 0.995 ** 100, 0.5 ** 100, 0.0]), rtol=1e-5, atol=0)


def test_position_noise_zero_for_opaque_and_covariance_shaped_otherwise():
    n = 20000
    # one anisotropic, rotated Gaussian repeated: scales (0.5, 0.2, 0.05), rotation 30 deg about z
    a = math.radians(30)
    q = torch.tensor([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)]).expand(n, 4).contiguous()
    s = torch.tensor([0.5, 0.2, 0.05])
    log_s = torch.log(s).expand(n, 3).contiguous()
    means = torch.zeros(n, 3)
    lr = 1e-4
    gen = torch.Generator().manual_seed(0)
    opaque = position_noise(means, q, log_s, torch.full((n,), 1.0 - 1e-7), lr, generator=gen)
    assert float(opaque.abs().max()) < 1e-20
    o = 0.01
    dx = position_noise(means, q, log_s, torch.full((n,), o), lr, generator=gen)
    k = (1 - o) ** 100 * 5e4 * lr
    R = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    sigma = R @ torch.diag(s ** 2) @ R.T
    expected_cov = k * k * sigma @ sigma.T  # dx = k Sigma z  ->  Cov = k^2 Sigma Sigma^T
    emp = (dx.T @ dx) / n
    torch.testing.assert_close(emp, expected_cov, rtol=0, atol=0.03 * float(expected_cov.abs().max()))
    # principal axis of the noise = the Gaussian's longest axis (R e_x)
    evals, evecs = torch.linalg.eigh(emp.double())
    assert abs(float(evecs[:, -1] @ R[:, 0].double())) > 0.999


# ------------------------------------------------------------------------------------------
# the stage
# ------------------------------------------------------------------------------------------

BACKEND = "auto"


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # On the shared 2-core machine two intra-op threads were up to 7x slower than one under load.
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from dpges.data.dataset import load_dataset
    from dpges.data.synth import SynthConfig, generate_scene

    root = tmp_path_factory.mktemp("stage_b") / "scene"
    generate_scene(SynthConfig(out_dir=root, width=32, height=32, num_train=6, num_test=2, seed=0, num_points=300))
    return load_dataset(root, num_random_points=300)


def _cfg(data, tmp_path, **kw):
    base = dict(data=data.root, out=tmp_path / "run", preset="tiny", iters_b=100, budget=1200, backend=BACKEND)
    base.update(kw)
    return TrainConfig(**base).resolve(bounded=data.bounded)


def test_schedule_scaling():
    assert mcmc_schedule(20_000) == {"start": 500, "every": 100, "until": 25_000, "sh_every": 1000}
    assert mcmc_schedule(30_000) == {"start": 500, "every": 100, "until": 25_000, "sh_every": 1000}
    assert mcmc_schedule(3_000) == {"start": 75, "every": 15, "until": 3750, "sh_every": 150}
    assert mcmc_schedule(100) == {"start": 2, "every": 10, "until": 125, "sh_every": 5}


def test_init_log_scales_grid():
    # a 3D grid of spacing h: the 3 nearest neighbours are all at distance h
    h = 0.3
    g = np.stack(np.meshgrid(*[np.arange(5) * h] * 3, indexing="ij"), -1).reshape(-1, 3)
    ls = init_log_scales(g.astype(np.float32))
    np.testing.assert_allclose(np.exp(ls), h, rtol=1e-5)
    # two points at distance d (k clamps to the point count): scale d
    np.testing.assert_allclose(np.exp(init_log_scales(np.array([[0, 0, 0], [0, 0, 2.0]], np.float32))), 2.0,
                               rtol=1e-6)


def test_initialisation(scene, tmp_path):
    from dpges.scene.params import rgb_to_sh

    st = StageB(_cfg(scene, tmp_path, colour="sb"), scene, "cpu")
    s = st.store
    n = scene.points.shape[0]
    assert st.cap == 600 and s["g.means"].shape == (n, 3)  # 300 points < cap: all kept, in order
    torch.testing.assert_close(s["g.means"], torch.from_numpy(scene.points).float())
    torch.testing.assert_close(s["g.sh_dc"][:, 0], rgb_to_sh(torch.from_numpy(scene.colors).float()))
    assert torch.equal(s["g.quats"], torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4))
    assert torch.equal(torch.sigmoid(s["g.opacity_raw"]), torch.full((n,), 0.5))
    ls = s["g.log_scales"]
    assert torch.equal(ls[:, 0], ls[:, 1]) and torch.equal(ls[:, 0], ls[:, 2])
    torch.testing.assert_close(ls[:, 0], torch.from_numpy(init_log_scales(scene.points)).float())
    sb = s["g.sb"].detach()
    assert sb.shape == (n, 2, 6) and "g.sh_rest" not in s.tensors
    assert bool((sb[..., :3] == 0).all()) and bool((sb[..., 5] == 0).all())
    assert 0 <= float(sb[..., 3].min()) and float(sb[..., 3].max()) <= math.pi
    assert 0 <= float(sb[..., 4].min()) and float(sb[..., 4].max()) <= 2 * math.pi
    assert float(sb[..., 4].std()) > 1.0  # drawn, not constant
    # more points than the cap: subsampled, without repeats
    small = StageB(_cfg(scene, tmp_path, budget=200), scene, "cpu")
    m = small.store["g.means"]
    assert m.shape[0] == 100 and torch.unique(m, dim=0).shape[0] == 100
    pts = torch.from_numpy(scene.points).float()
    assert bool(((m[:, None, :] == pts[None]).all(-1)).any(1).all())  # every row is an input point
    # SH mode: rest coefficients of the configured degree, zero
    sh = StageB(_cfg(scene, tmp_path, colour="sh", sh_degree=2), scene, "cpu")
    assert sh.store["g.sh_rest"].shape == (n, 8, 3) and bool((sh.store["g.sh_rest"] == 0).all())
    assert "g.sb" not in sh.store.tensors


def test_splat_points_initialisation(scene, tmp_path):
    """init_b = "splats": stage A's surfel and leftover centres, colours clip(0.5 + C0 DC, 0, 1)."""
    from dpges.kernels.colour import SH_C0
    from dpges.scene.params import GaussianSet, SurfelSet
    from dpges.train.stage_a import StageAResult
    from dpges.train.stage_b import splat_points

    g = torch.Generator().manual_seed(3)
    ns, ng = 7, 5
    surf = SurfelSet(means=torch.randn(ns, 3, generator=g), quats=torch.randn(ns, 4, generator=g),
                     log_scales=torch.randn(ns, 2, generator=g), sh=3 * torch.randn(ns, 4, 3, generator=g),
                     eps=torch.zeros(ns))
    left = GaussianSet(means=torch.randn(ng, 3, generator=g), quats=torch.randn(ng, 4, generator=g),
                       log_scales=torch.randn(ng, 3, generator=g), opacity_raw=torch.randn(ng, generator=g),
                       sh=3 * torch.randn(ng, 4, 3, generator=g))
    res = StageAResult(surfels=surf, leftovers=left, stats={})
    pts, cols = splat_points(res)
    np.testing.assert_array_equal(pts, torch.cat([surf.means, left.means]).numpy())
    want = np.clip(0.5 + SH_C0 * torch.cat([surf.sh[:, 0], left.sh[:, 0]]).numpy(), 0.0, 1.0)
    np.testing.assert_allclose(cols, want, rtol=0, atol=1e-6)
    assert cols.min() == 0.0 and cols.max() == 1.0  # 3 randn DCs leave [0, 1] both ways: the clip acts
    # StageB starts from the given points, not the dataset's
    st = StageB(_cfg(scene, tmp_path, init_b="splats"), scene, "cpu", points=(pts, cols))
    torch.testing.assert_close(st.store["g.means"], torch.from_numpy(pts).float())
    torch.testing.assert_close(st.store["g.log_scales"][:, 0], torch.from_numpy(init_log_scales(pts)).float())


def test_no_points_is_a_clear_error(scene, tmp_path):
    import copy

    from dpges.train.densify import TrainingError

    empty = copy.copy(scene)
    empty.points = np.zeros((0, 3), np.float32)
    empty.colors = np.zeros((0, 3), np.float32)
    with pytest.raises(TrainingError, match="no initial points"):
        StageB(_cfg(scene, tmp_path), empty, "cpu")


def _mean_train_loss(st: StageB) -> float:
    from dpges.train.losses import rgb_loss

    with torch.no_grad():
        return float(np.mean([float(rgb_loss(st.render(v.camera)[0].color, st.data.image(v)))
                              for v in st.data.train]))


@pytest.mark.parametrize("colour", ["sb", "sh"])
def test_loss_falls_and_result(scene, tmp_path, colour):
    st = StageB(_cfg(scene, tmp_path, colour=colour, sh_degree=1), scene, "cpu")
    before = _mean_train_loss(st)
    events = {}
    for _ in range(100):
        f = st.step()
        for k in ("relocated", "added"):
            events[k] = events.get(k, 0) + f.get(k, 0)
        assert math.isfinite(f["loss"]) and f["n_gaussians"] <= st.cap
    after = _mean_train_loss(st)
    assert st.iteration == 100
    print(f"mean train loss {before:.4f} -> {after:.4f}")
    assert after < 0.6 * before, (before, after)
    assert events["added"] > 0 and f["n_gaussians"] == 300 + events["added"]
    res = st.result()
    res.validate()
    assert res.opacity_activation == "sigmoid" and len(res) == f["n_gaussians"]
    assert (res.sb is not None) == (colour == "sb")
    assert res.sh.shape[1] == (1 if colour == "sb" else 4)
    # stage C's conversion accepts it unchanged in size
    from dpges.train.convert import to_colour_model

    conv = to_colour_model(res.clone(), colour, sh_degree=3)
    assert len(conv) == len(res)


@pytest.fixture
def deterministic():
    # The PyTorch reference rasterizer's backward accumulates with index_put_(accumulate=True),
    # whose CPU kernel adds in a thread-dependent order unless deterministic algorithms are on.
    old = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(old)


def test_resume_is_bit_exact(scene, tmp_path, deterministic):
    cfg = _cfg(scene, tmp_path, iters_b=30, budget=800)
    a = StageB(cfg, scene, "cpu")
    for _ in range(10):
        a.step()
    ck = tmp_path / "stage_B.pt"
    save_checkpoint(ck, {"state": a.state_dict()})
    log_a = [a.step() for _ in range(10)]
    b = StageB(cfg, scene, "cpu")
    b.load_state_dict(load_checkpoint(ck)["state"])
    assert b.iteration == 10
    log_b = [b.step() for _ in range(10)]
    assert log_a == log_b
    assert any("added" in f for f in log_a)  # the resumed part includes an MCMC step
    sa, sb = a.store.state_dict(), b.store.state_dict()
    assert sa["tensors"].keys() == sb["tensors"].keys()
    for k in sa["tensors"]:
        assert torch.equal(sa["tensors"][k], sb["tensors"][k]), k
    for ga, gb in zip(sa["optimizer"], sb["optimizer"]):
        assert ga["name"] == gb["name"] and ga["lr"] == gb["lr"]
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(torch.as_tensor(ga["state"][key]), torch.as_tensor(gb["state"][key])), (ga["name"], key)
