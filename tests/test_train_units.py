"""Unit tests of the training building blocks against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from dpges.scene.margin import compute_margin, initial_margin, knn_median_margin, mean_margin_near
from dpges.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from dpges.train.config import TrainConfig
from dpges.train.losses import rgb_loss, surfel_scale_loss, transmittance_loss
from dpges.train.optim import ParamStore


def test_initial_margin_is_two_times_scale_sum():
    s = torch.tensor([[0.1, 0.2], [1.0, 3.0]])
    assert torch.allclose(initial_margin(s), torch.tensor([0.6, 8.0]))
    assert torch.allclose(initial_margin(s, factor=1.75), torch.tensor([0.525, 7.0]))


def test_knn_median_margin_hand_example():
    # Two clusters far apart: 3 surfels at x=0,1,2.5 (eps 1, 5, 3) and one at x=100 (eps 50).
    means = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2.5, 0, 0], [100, 0, 0]])
    eps0 = torch.tensor([1.0, 5.0, 3.0, 50.0])
    # k=3 includes self: surfel 0 -> {0,1,2} -> median(1,5,3)=3; surfel 3 -> {3,2,1} -> median(50,3,5)=5
    out = knn_median_margin(means, eps0, k=3)
    assert out.tolist() == [3.0, 3.0, 3.0, 5.0]
    # k=2 (even count): torch.median takes the lower middle value; surfel 0 -> {0,1} -> min(1,5)=1,
    # surfel 1 -> {1,0} -> 1, surfel 2 -> {2,1} -> min(3,5)=3, surfel 3 -> {3,2} -> min(50,3)=3
    out2 = knn_median_margin(means, eps0, k=2)
    assert out2.tolist() == [1.0, 1.0, 3.0, 3.0]


def test_compute_margin_raw_vs_smooth_and_k_clamped():
    means = torch.randn(5, 3)
    scales = torch.rand(5, 2) + 0.1
    raw = compute_margin(means, scales, smooth=False)
    assert torch.allclose(raw, 2 * scales.sum(1))
    # k larger than N: every surfel sees all 5 -> all get the same median
    sm = compute_margin(means, scales, k=16)
    assert torch.allclose(sm, sm[0].expand(5))
    assert sm[0] == raw.median()


def test_mean_margin_near():
    surf = torch.tensor([[0.0, 0, 0], [1, 0, 0], [10, 0, 0]])
    eps = torch.tensor([2.0, 4.0, 100.0])
    q = torch.tensor([[0.4, 0, 0], [9.0, 0, 0]])
    out = mean_margin_near(q, surf, eps, k=2)
    assert out.tolist() == [3.0, 52.0]
    assert torch.isinf(mean_margin_near(q, surf[:0], eps[:0])).all()


def test_scale_loss_hand_value():
    ls = torch.log(torch.tensor([[1.0, 4.0], [9.0, 1.0]]))
    # sqrt(1*4)=2, sqrt(9*1)=3 -> mean 2.5
    assert math.isclose(surfel_scale_loss(ls).item(), 2.5, rel_tol=1e-6)
    assert surfel_scale_loss(torch.zeros(0, 2)).item() == 0.0


def test_transmittance_loss_mask_and_value():
    t = torch.tensor([[0.5, 0.0], [1.0, 0.2]])
    n = torch.tensor([[2, 3], [1, 1]])
    # masked pixels: (0,0): (1-.5)^2 = .25 ; (0,1): (1-0)^2 = 1 ; others masked out -> sum 1.25 / 4
    assert math.isclose(transmittance_loss(t, n).item(), 1.25 / 4, rel_tol=1e-6)
    t.requires_grad_(True)
    transmittance_loss(t, n).backward()
    # d/dT of (1-T)^2/4 = -2(1-T)/4 on masked pixels, 0 elsewhere
    assert torch.allclose(t.grad, torch.tensor([[-0.25, -0.5], [0.0, 0.0]]))


def test_rgb_loss_identical_zero_and_l1_part():
    img = torch.rand(16, 16, 3)
    assert rgb_loss(img, img).item() == pytest.approx(0.0, abs=1e-6)
    gt = img.clone()
    shifted = (img + 0.1)
    # pure L1 part (lambda 0): 0.1
    assert rgb_loss(shifted, gt, lambda_dssim=0.0).item() == pytest.approx(0.1, rel=1e-5)


def test_param_store_append_keep_reset_and_roundtrip(tmp_path):
    store = ParamStore({"g.means": torch.zeros(3, 3), "g.opacity": torch.zeros(3), "s.eps": torch.ones(2)},
                       {"g.means": 0.1, "g.opacity": 0.2})
    loss = (store["g.means"] * torch.arange(3.0)[:, None]).sum() + store["g.opacity"].sum()
    loss.backward()
    store.step()
    m_before = store.optimizer.state[store["g.means"]]["exp_avg"].clone()
    store.append("g", {"means": torch.ones(2, 3), "opacity": torch.ones(2)})
    assert store["g.means"].shape == (5, 3) and store["g.means"].requires_grad
    st = store.optimizer.state[store["g.means"]]
    assert torch.equal(st["exp_avg"][:3], m_before) and torch.equal(st["exp_avg"][3:], torch.zeros(2, 3))
    keep = torch.tensor([True, False, True, True, False])
    store.keep("g", keep)
    assert store["g.means"].shape == (3, 3)
    assert torch.equal(store.optimizer.state[store["g.means"]]["exp_avg"][:2], m_before[[0, 2]])
    store.reset_moments("g", torch.tensor([1]))
    assert store.optimizer.state[store["g.means"]]["exp_avg"][1].abs().sum() == 0
    assert not store["s.eps"].requires_grad  # not optimised
    # the optimiser still steps the resized tensors
    (store["g.means"].sum()).backward()
    store.step()
    save_checkpoint(tmp_path / "c.pt", {"store": store.state_dict()})
    back = ParamStore.from_state_dict(load_checkpoint(tmp_path / "c.pt")["store"])
    assert torch.equal(back["g.means"], store["g.means"])
    assert torch.equal(back.optimizer.state[back["g.means"]]["exp_avg_sq"],
                       store.optimizer.state[store["g.means"]]["exp_avg_sq"])
    assert back.get_lr("g.opacity") == pytest.approx(0.2)


def test_param_store_step_same_bits_at_any_thread_count():
    """The Adam step runs on the kernels' threads inside kernel_threads (torch_on_kernel_threads);
    the update is elementwise, so 1 and 2 threads give bitwise the same parameters, and torch's
    own thread count is back to 1 after the step."""
    from dpges.kernels._build import kernel_threads

    results = []
    for n in (1, 2):
        g = torch.Generator().manual_seed(0)
        store = ParamStore({"g.means": torch.randn(50_001, 3, generator=g), "g.sh": torch.randn(4097, 4, 3, generator=g)},
                           {"g.means": 1e-2, "g.sh": 3e-3})
        inside = []
        adam_step = store.optimizer.step
        store.optimizer.step = lambda *a, **k: inside.append(torch.get_num_threads()) or adam_step(*a, **k)
        with kernel_threads(n):
            for _ in range(3):
                for name in ("g.means", "g.sh"):
                    store[name].grad = torch.randn(store[name].shape, generator=g)
                store.step()
                assert torch.get_num_threads() == 1
        assert inside == [n] * 3  # the step itself ran on the kernels' threads
        results.append([store[k].detach().clone() for k in ("g.means", "g.sh")])
    for a, b in zip(*results):
        assert torch.equal(a, b)
    assert not torch.equal(results[0][0], torch.randn(50_001, 3, generator=torch.Generator().manual_seed(0)))


def test_checkpoint_atomic_and_errors(tmp_path):
    p = tmp_path / "ckpt.pt"
    save_checkpoint(p, {"a": torch.arange(3)})
    save_checkpoint(p, {"a": torch.arange(4)})
    assert load_checkpoint(p)["a"].tolist() == [0, 1, 2, 3]
    assert [f.name for f in tmp_path.iterdir()] == ["ckpt.pt"]  # no temp files left
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(tmp_path / "bad.pt")


def test_config_resolve_presets_and_modes():
    cfg = TrainConfig(data="d", out="o").resolve(bounded=True)
    assert cfg.iters_c == 8000 and cfg.colour == "sb" and cfg.num_layers == 3 and cfg.lambda_scale == 1e-5
    assert TrainConfig(data="d", out="o", mode="base").resolve(bounded=False).lambda_scale == 5e-5
    ges = TrainConfig(data="d", out="o", mode="ges").resolve(bounded=False)
    assert ges.rim_weight == 255.0 and ges.num_layers == 1 and ges.trans_grad is False and ges.colour == "sh"
    assert ges.lambda_scale == 0.0  # a DP-GES loss; GES mode has none (config.py MODES)
    assert TrainConfig(data="d", out="o", mode="ges", lambda_scale=1e-5).resolve().lambda_scale == 1e-5
    # explicit flags beat the mode
    cfg2 = TrainConfig(data="d", out="o", mode="ges", num_layers=2).resolve()
    assert cfg2.num_layers == 2
    with pytest.raises(ValueError, match="num-layers"):
        TrainConfig(data="d", out="o", num_layers=5).resolve()


def _handover_stage(**cfg_kw):
    from types import SimpleNamespace

    from dpges.scene.params import GaussianSet, SurfelSet
    from dpges.train.stage_c import StageC

    g = torch.Generator().manual_seed(0)
    ns, ng = 20, 30
    surfels = SurfelSet(means=torch.randn(ns, 3, generator=g), quats=torch.randn(ns, 4, generator=g),
                        log_scales=torch.log(0.02 + 0.05 * torch.rand(ns, 2, generator=g)),
                        sh=torch.randn(ns, 16, 3, generator=g), eps=torch.zeros(ns))
    gaussians = GaussianSet(means=torch.randn(ng, 3, generator=g), quats=torch.randn(ng, 4, generator=g),
                            log_scales=torch.randn(ng, 3, generator=g) - 3, opacity_raw=torch.randn(ng, generator=g),
                            sh=torch.randn(ng, 16, 3, generator=g), opacity_activation="sigmoid")
    cam = SimpleNamespace(width=64, height=48)
    data = SimpleNamespace(train=[SimpleNamespace(camera=cam)] * 3, scene_extent=2.0, background=(1.0, 1.0, 1.0),
                           bounded=True)
    cfg = TrainConfig(data="d", out="o", **cfg_kw).resolve(bounded=True)
    return StageC(cfg, data, "cpu", surfels=surfels, gaussians=gaussians), surfels


def test_stage_c_handover_scales_and_learning_rates():
    # paper preset: surfel scales copied, the spec's learning rates
    paper, surfels = _handover_stage(preset="paper")
    assert torch.equal(paper.store["s.log_scales"], surfels.log_scales)
    assert paper.store.get_lr("g.opacity_raw") == pytest.approx(2.5e-4)
    assert paper.store.get_lr("g.means") == pytest.approx(1.6e-5 * 2.0)
    # cpu preset: surfels shrunk by 0.6 before eps is computed, Gaussian position/opacity lr x5
    cpu, _ = _handover_stage(preset="cpu")
    assert cpu.cfg.surfel_scale_c == 0.6 and cpu.cfg.lr_scale_c == 5.0
    assert torch.allclose(cpu.store["s.log_scales"], surfels.log_scales + math.log(0.6))
    assert torch.allclose(cpu.store["s.eps"], compute_margin(surfels.means, 0.6 * surfels.scales(), factor=2.0,
                                                             smooth=True))
    assert cpu.store.get_lr("g.opacity_raw") == pytest.approx(5 * 2.5e-4)
    assert cpu.store.get_lr("g.means") == pytest.approx(5 * 1.6e-5 * 2.0)
    # surfel and colour rates are not scaled
    assert cpu.store.get_lr("s.means") == paper.store.get_lr("s.means")
    assert cpu.store.get_lr("g.sh_dc") == paper.store.get_lr("g.sh_dc")
    # surfel log-scales: 5e-4 in every preset (METHOD.md §17.1), Gaussians keep 3DGS's 5e-3;
    # the option reaches the optimiser, 0 freezes the surfel scales
    for stage in (paper, cpu):
        assert stage.store.get_lr("s.log_scales") == pytest.approx(5e-4)
        assert stage.store.get_lr("g.log_scales") == pytest.approx(5e-3)
    frozen, _ = _handover_stage(preset="cpu", lr_surfel_scale_c=0.0)
    assert frozen.store.get_lr("s.log_scales") == 0.0
    fast, _ = _handover_stage(preset="cpu", lr_surfel_scale_c=5e-3)
    assert fast.store.get_lr("s.log_scales") == pytest.approx(5e-3)
