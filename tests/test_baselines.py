"""The baseline modes (3dgs, 2dgs), the per-mode help text and ``--print-config``."""

from __future__ import annotations

import json

import pytest
import torch

from dpges.cli import main
from dpges.train.config import PRESETS, TrainConfig

SMALL = dict(preset="tiny", iters_a=40, iters_b=30, iters_c=20, budget=600, threads=1)


def test_baselines_train_for_the_full_models_total_iterations(tmp_path):
    for mode, own in (("3dgs", "iters_b"), ("2dgs", "iters_a")):
        r = TrainConfig(data=tmp_path, out=tmp_path / "o", mode=mode, **SMALL).resolve(bounded=True)
        assert getattr(r, own) == 40 + 30 + 20
        assert sum((r.iters_a, r.iters_b, r.iters_c)) == 90
    p = PRESETS["cpu"]
    r = TrainConfig(data=tmp_path, out=tmp_path / "o", mode="2dgs").resolve(bounded=True)
    assert r.iters_a == p["iters_a"] + p["iters_b"] + p["iters_c"]
    assert r.cap_a == p["budget"]  # grown to the whole budget, not stage A's cap
    assert r.densify_until_a == round(p["densify_until_a"] * r.iters_a / p["iters_a"])
    r3 = TrainConfig(data=tmp_path, out=tmp_path / "o", mode="3dgs").resolve(bounded=True)
    assert r3.init_b == "points" and r3.colour == "sh"  # the mode wins over the cpu preset's splats
    full = TrainConfig(data=tmp_path, out=tmp_path / "o").resolve(bounded=True)
    assert full.init_b == p["init_b"] and full.colour == "sb"


def test_help_names_the_per_mode_and_per_preset_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    # a mode-dependent switch no longer claims "(default: off)"
    assert "(default: mode full on, base on, ges off; unused in mode 3dgs, 2dgs)" in text
    assert "mode full 3, base 3, ges 1" in text  # --num-layers
    assert "preset paper 20000, cpu 4000, tiny 400" in text  # --iters-a
    assert "mode 2dgs A + B + C" in text
    assert "5e-5 unbounded" in text  # --lambda-scale


def test_print_config_prints_the_resolved_config_and_writes_nothing(tiny_scene, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", str(tiny_scene), str(out), "--mode", "ges", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert not out.exists()
    assert cfg["mode"] == "ges" and cfg["num_layers"] == 1 and cfg["rim_weight"] == 255.0
    assert cfg["trans_grad"] is False and cfg["lambda_scale"] == 0.0 and cfg["iters_c"] == PRESETS["cpu"]["iters_c"]
    assert main(["train", str(tiny_scene), str(out), "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["trans_grad"] is True and cfg["lambda_scale"] == 1e-5  # synthetic = bounded


@pytest.fixture(scope="module")
def baseline_runs(tiny_scene, tmp_path_factory):
    from dpges.train.pipeline import train

    runs = {}
    for mode in ("3dgs", "2dgs"):
        out = tmp_path_factory.mktemp("base") / mode
        s = train(TrainConfig(data=tiny_scene, out=out, mode=mode, **SMALL), progress=False)
        assert s["finished"] and s["n_surfels"] == 0 and 0 < s["n_gaussians"] <= SMALL["budget"]
        runs[mode] = out
    return runs


@pytest.mark.parametrize("mode", ["3dgs", "2dgs"])
def test_baseline_model_records_its_kind_and_renders_with_its_rasterizer(baseline_runs, mode):
    from dpges.kernels.sorted_render import render_sorted
    from dpges.render.model import open_model
    from dpges.render.offline import frame_renderer

    run = baseline_runs[mode]
    stages = json.loads((run / "stages.json").read_text())
    assert set(stages) == ({"B"} if mode == "3dgs" else {"A"})
    assert stages[next(iter(stages))]["iterations"] == 90
    opened = open_model(run)
    assert opened.settings.kind == mode and opened.settings_source == "the file"
    data = opened.dataset()
    cam = data.test[0].camera
    img = frame_renderer(opened, "dpges")(cam, data.background)
    g = opened.model.gaussians.activated()
    ref, depth, alpha = render_sorted(mode, g, cam.viewmat("cpu"), cam.K_tensor("cpu"), cam.width, cam.height,
                                      torch.tensor(data.background, dtype=torch.float32))
    assert torch.equal(img, ref)
    assert float(alpha.max()) > 0.5 and float(depth.max()) > 0  # it drew something, with a depth
    # the DP-GES compositor would draw these Gaussians differently (unsorted weighted sum)
    from dpges.render.model import OpenedModel
    from dpges.scene.settings import RenderSettings

    as_dpges = OpenedModel(model=opened.model, settings=RenderSettings(), path=opened.path)
    assert not torch.allclose(frame_renderer(as_dpges, "dpges")(cam, data.background), img, atol=1e-3)


def test_baseline_models_eval_and_refuse_the_gl_viewer(baseline_runs, capsys):
    run = baseline_runs["3dgs"]
    assert main(["eval", str(run), "--no-lpips", "--no-save-images"]) == 0
    m = json.loads((run / "eval" / "metrics.json").read_text())
    assert m["render_settings"]["kind"] == "3dgs" and "sorted 3dgs" in m["renderer"] and m["psnr"] > 10
    capsys.readouterr()
    assert main(["export-web", str(run), str(run / "site")]) == 1
    err = capsys.readouterr().err
    assert "3dgs baseline model" in err and "dpges render" in err
    assert main(["eval", str(run), "--renderer", "gl", "--no-lpips"]) == 1
    assert "3dgs baseline model" in capsys.readouterr().err


@pytest.mark.parametrize("args, needle", [
    (["--mode", "3dgs", "--init-b", "splats"], "no stage A to take splats from"),
    (["--mode", "3dgs", "--geo"], "no surfels"),
    (["--mode", "2dgs", "--colour", "sb"], "SH colour"),
    (["--mode", "3dgs", "--num-layers", "2"], "--num-layers"),
])
def test_options_a_baseline_cannot_honour_are_refused(tiny_scene, tmp_path, capsys, args, needle):
    assert main(["train", str(tiny_scene), str(tmp_path / "o"), *args]) == 2
    assert needle in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_baseline_resume_resolves_the_iterations_as_the_run_did(tiny_scene, tmp_path, capsys):
    from dpges.train.pipeline import train

    out = tmp_path / "b"
    args = ["--mode", "2dgs", "--preset", "tiny", "--iters-a", "30", "--iters-b", "10", "--iters-c", "10",
            "--budget", "600", "--threads", "1"]
    cfg = TrainConfig(data=tiny_scene, out=out, mode="2dgs", preset="tiny", iters_a=30, iters_b=10, iters_c=10,
                      budget=600, threads=1)
    assert not train(cfg, max_iterations=20, progress=False)["finished"]
    assert main(["train", str(tiny_scene), str(out), *args, "--resume"]) == 0  # 50 = 30 + 10 + 10 either way
    assert json.loads((out / "stages.json").read_text())["A"]["iterations"] == 50
    capsys.readouterr()
    assert main(["train", str(tiny_scene), str(out), "--resume", "--iters-a", "31"]) == 1
    err = capsys.readouterr().err  # B and C come from the tiny preset here: 31 + 120 + 150
    assert "--iters-a 31 (= 301 in mode 2dgs) (the run has 50)" in err


def test_arguments_after_double_dash_are_refused_where_not_taken(tiny_scene, tmp_path, capsys):
    assert main(["bench", "quality", str(tiny_scene), "--out", str(tmp_path), "--", "--seeds", "1"]) == 2
    assert "not taken by this command" in capsys.readouterr().err
