"""L_geo (METHOD.md §7, §12-A20): its gradients (reference vs compiled vs float64 finite
differences) and its effect in stage C."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from torch.autograd import gradcheck

from kernel_scenes import random_scene, surfel_margins
from dpges.kernels.composite import RenderOptions, SurfelParams, render_dpges
from dpges.train.losses import geo_loss

F64 = torch.float64
#: distance from every discontinuity of the model (as tests/test_kernels_reference.py)
BAND = 1e-3
W = H = 10


def _scene():
    # 4 surfels on 10x10: 93 of 100 pixels pass the 1 - T_K > 0.5 mask, with rims (0 < A < 1)
    return random_scene(W, H, n_surfels=4, n_gaussians=3, seed=6, sh_degree=0, s_sigma_px=(1.5, 3.0))


def _refs(sc, depth):
    """Reference maps away from the |D_s - D_r| kink: D_r = D_s ± 0.2, N_r random unit vectors
    facing the camera (as the 2DGS normals are)."""
    g = torch.Generator().manual_seed(1)
    sign = torch.where(torch.rand(H, W, generator=g, dtype=F64) < 0.5, -1.0, 1.0).to(F64)
    d_ref = torch.where(depth > 0, depth + 0.2 * sign, torch.zeros_like(depth))
    n = torch.randn(H, W, 3, generator=g, dtype=F64)
    fwd = sc.viewmat[2, :3]  # camera +z in world coordinates
    n = torch.where(((n * fwd).sum(-1) > 0)[..., None], -n, n)
    return d_ref, torch.nn.functional.normalize(n, dim=-1)


def _geo(sc, means, quats, scales, refs, backend):
    s = sc.surfels
    out = render_dpges(SurfelParams(means, quats, scales, s.sh, s.eps), sc.gaussians, sc.viewmat, sc.K, W, H,
                       sc.background, RenderOptions(backend=backend, return_maps=True))
    loss, parts = geo_loss(out.peel.depth, out.peel.normal, out.peel.trans[..., -1], refs[0], refs[1], sc.viewmat,
                           sc.K, (0.1, 0.05, 0.05))
    return loss, parts, out


def test_scene_is_smooth_and_exercises_every_term():
    sc = _scene()
    s = sc.surfels
    _, parts, out = _geo(sc, s.means, s.quats, s.scales, _refs(sc, torch.zeros(H, W, dtype=F64) + 1), "torch")
    m = surfel_margins(out.surfel_proj, W, H)
    assert m["support"] > BAND and m["gate"] > BAND and m["depth_gap"] > BAND, m
    cov = 1 - out.peel.trans[..., -1]
    assert (cov - 0.5).abs().min() > BAND  # the (detached) pixel mask cannot flip under a small step
    assert ((cov > 0) & (cov < 1e-6)).sum() == 0  # the max(1 - T_K, 1e-6) clamp is not active
    assert 50 < int((cov > 0.5).sum()) < H * W  # some pixels are masked out
    A = out.peel.alphas
    assert ((A > 0) & (A < 1)).sum() > 5  # rims: the gate passes gradient to the geometry
    for k in ("sd", "sn", "sdn"):
        assert parts[k] > 0.01, parts


def test_geo_loss_gradcheck_float64_reference():
    """Finite differences of L_geo (through D_s, N_s, V(D_s)) w.r.t. surfel positions, rotations, scales."""
    sc = _scene()
    s = sc.surfels
    with torch.no_grad():
        _, _, out = _geo(sc, s.means, s.quats, s.scales, _refs(sc, torch.ones(H, W, dtype=F64)), "torch")
    refs = _refs(sc, out.peel.depth)
    leaves = [t.detach().clone().requires_grad_(True) for t in (s.means, s.quats, s.scales)]
    assert gradcheck(lambda m, q, sc_: _geo(sc, m, q, sc_, refs, "torch")[0], leaves)
    # each term on its own too (a sign error in one could hide behind the others)
    for i, key in enumerate(("sd", "sn", "sdn")):
        assert gradcheck(lambda m, q, sc_: _geo(sc, m, q, sc_, refs, "torch")[1][key], leaves), key


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_geo_loss_compiled_matches_reference(dtype):
    sc = random_scene(29, 23, 10, 4, seed=9, dtype=dtype, s_sigma_px=(1.5, 4.0))
    s = sc.surfels
    grads, losses = {}, {}
    for backend in ("torch", "cpp"):
        o = render_dpges(s, sc.gaussians, sc.viewmat, sc.K, 29, 23, sc.background,
                         RenderOptions(backend="torch", return_maps=True))
        d = o.peel.depth.detach()
        g = torch.Generator().manual_seed(2)
        d_ref = torch.where(d > 0, d * (1 + 0.1 * torch.randn(d.shape, generator=g, dtype=F64).to(dtype)), d * 0)
        n_ref = torch.nn.functional.normalize(o.peel.normal.detach() + 0.3 * torch.randn(
            o.peel.normal.shape, generator=g, dtype=F64).to(dtype), dim=-1)
        leaves = [t.detach().clone().requires_grad_(True) for t in (s.means, s.quats, s.scales)]
        out = render_dpges(SurfelParams(*leaves, s.sh, s.eps), sc.gaussians, sc.viewmat, sc.K, 29, 23, sc.background,
                           RenderOptions(backend=backend, return_maps=True))
        loss, _ = geo_loss(out.peel.depth, out.peel.normal, out.peel.trans[..., -1], d_ref, n_ref, sc.viewmat,
                           sc.K, (0.1, 0.05, 0.05))
        loss.backward()
        losses[backend] = loss.detach()
        grads[backend] = [t.grad for t in leaves]
    tol = 1e-9 if dtype == torch.float64 else 2e-4
    assert abs(float(losses["torch"] - losses["cpp"])) <= tol * abs(float(losses["torch"]))
    for name, a, b in zip(("means", "quats", "scales"), grads["torch"], grads["cpp"]):
        assert a.abs().max() > 0, name
        assert (a - b).abs().max() <= tol * a.abs().max(), (name, float((a - b).abs().max()), float(a.abs().max()))


# ----------------------------------------------------------------------------------------------
# stage C


def _stage_c(run, **overrides):
    """Stage C of the tiny run (its saved stage-A/B results), with --geo maps from its stage-A state."""
    from dpges.data.dataset import load_dataset
    from dpges.train.checkpoint import load_checkpoint
    from dpges.train.config import TrainConfig
    from dpges.train.stage_a import StageA
    from dpges.train.stage_c import StageC

    saved = json.loads((run / "config.json").read_text())
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in saved.items() if k in names})
    cfg = dataclasses.replace(cfg, **overrides)
    data = load_dataset(cfg.data, downscale=cfg.downscale, background=cfg.background)
    ck = run / "checkpoints"
    a = load_checkpoint(ck / "stage_A_result.pt")["result"]
    b = load_checkpoint(ck / "stage_B_result.pt")["result"]
    refs = None
    if cfg.geo:
        sa = StageA(dataclasses.replace(cfg, geo=True), data, torch.device("cpu"))
        sa.load_state_dict(load_checkpoint(ck / "stage_A.pt")["state"])
        ra = sa.result()
        refs = (ra.depth_ref, ra.normal_ref)
    torch.manual_seed(0)
    return StageC(cfg, data, torch.device("cpu"), surfels=a.surfels, gaussians=b, geo_ref=refs)


def _train_c(stage, n):
    rows = [stage.step() for _ in range(n)]
    return {k: v.detach().clone() for k, v in stage.store.prefix("s").items()}, rows, stage


@torch.no_grad()
def _geo_terms(stage, refs):
    """Sum over the training views of L_sd + L_sn + L_sdn (unit weights) for the stage's surfels."""
    total = 0.0
    for view in stage.data.train:
        cam = view.camera
        out = stage.render(cam, return_maps=True)
        loss, _ = geo_loss(out.peel.depth, out.peel.normal, out.peel.trans[..., -1], refs[0][view.index],
                           refs[1][view.index], cam.viewmat("cpu"), cam.K_tensor("cpu"), (1.0, 1.0, 1.0))
        total += float(loss)
    return total


@pytest.fixture(scope="module")
def plain_c(tiny_full_run):
    return _train_c(_stage_c(tiny_full_run), 12)


def test_geo_with_zero_weights_equals_no_geo(tiny_full_run, plain_c):
    zero, rows, _ = _train_c(_stage_c(tiny_full_run, geo=True, lambda_sd=0.0, lambda_sn=0.0, lambda_sdn=0.0), 12)
    assert all("l_sd" in r and r["l_sd"] > 0 for r in rows)  # the terms were computed, with weight 0
    for k, v in plain_c[0].items():
        assert torch.equal(v, zero[k]), k


def test_geo_changes_the_surfels_towards_the_reference(tiny_full_run, plain_c):
    geo, rows, stage = _train_c(_stage_c(tiny_full_run, geo=True, lambda_sd=1.0, lambda_sn=0.5, lambda_sdn=0.5), 12)
    moved = {k: float((plain_c[0][k] - geo[k]).abs().max()) for k in ("means", "quats", "log_scales")}
    assert all(v > 1e-6 for v in moved.values()), moved
    # after the same iterations on the same views, the --geo surfels fit the stage-A maps better
    assert _geo_terms(stage, stage.geo_ref) < _geo_terms(plain_c[2], stage.geo_ref)


def test_geo_without_reference_maps_is_a_clear_error(tiny_full_run):
    from dpges.data.dataset import load_dataset
    from dpges.train.densify import TrainingError
    from dpges.train.stage_c import StageC

    cfg = _stage_c(tiny_full_run).cfg
    data = load_dataset(cfg.data)
    with pytest.raises(TrainingError, match="--geo: stage A left no reference"):
        StageC(dataclasses.replace(cfg, geo=True), data, torch.device("cpu"), geo_ref=(None, None))
    with pytest.raises(TrainingError, match="do not match training view"):
        StageC(dataclasses.replace(cfg, geo=True), data, torch.device("cpu"), geo_ref=({}, {}))


def test_geo_run_resumes_inside_stage_c(tiny_full_run, tmp_path):
    """A --geo run killed in stage C resumes with the stage-A maps (from stage_A_result.pt) and logs
    L_geo.  To stay fast it starts from the tiny run's finished stage-A state (its 2DGS does not
    depend on --geo; only the maps stage A hands on do)."""
    import shutil

    from dpges.train.config import TrainConfig
    from dpges.train.pipeline import train

    out = tmp_path / "geo"
    (out / "checkpoints").mkdir(parents=True)
    shutil.copy(tiny_full_run / "checkpoints" / "stage_A.pt", out / "checkpoints" / "stage_A.pt")
    saved = json.loads((tiny_full_run / "config.json").read_text())
    saved.update(geo=True, iters_c=40, out=str(out), checkpoint_every=10)
    (out / "config.json").write_text(json.dumps(saved))
    s1 = train(TrainConfig(data=saved["data"], out=out, resume=True, threads=2), max_iterations=100 + 20,
               progress=False)
    assert not s1["finished"] and (out / "checkpoints" / "stage_C.pt").exists()
    s2 = train(TrainConfig(data=saved["data"], out=out, resume=True, threads=2), progress=False)
    assert s2["finished"]
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["iter"]) for r in rows if r.get("event") == "resumed"] == [("A", 600), ("C", 20)]
    c_rows = [r for r in rows if r.get("stage") == "C" and "loss" in r]
    assert c_rows and all(r["l_sd"] > 0 and 0 <= r["l_sn"] <= 2 for r in c_rows)
