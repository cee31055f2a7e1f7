"""``dpges bench fps``: the JSON it writes, GES's matrices format, and bad options.

Small and fast: a tiny procedural model rendered at a small size (the protocol's 1920x1080 is
shrunk through ``dpges.eval.fps.FPS_SIZE``), two cameras, one round.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dpges.cli import main
from dpges.data.camera import Camera
from dpges.eval import fps
from dpges.eval.fps import camera_to_matrices, procedural_model, read_matrices, write_matrices

CONFIGS = ["K=1", "K=2", "K=3", "K=4", "ges"]


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from dpges.scene.ply import save_ply

    path = tmp_path_factory.mktemp("fps") / "model.ply"
    save_ply(path, procedural_model(300, 3000, seed=1))
    return path


def _cameras() -> list[Camera]:
    """Varied poses and intrinsics: off-centre principal point, fx != fy, non-default near/far."""
    out = []
    rng = np.random.default_rng(0)
    for i in range(4):
        eye = rng.normal(size=3) * 3 + [0.0, 0.0, 4.0]
        cam = Camera.look_at(eye, rng.normal(size=3) * 0.2, [0.0, 0.0, 1.0], 300.0 + 40 * i, 310.0 - 20 * i,
                             80.0 + 3 * i, 45.0 - 2 * i, 160, 90, near=0.05 + 0.01 * i, far=80.0 + i)
        out.append(cam)
    return out


def test_bench_fps_writes_a_row_per_configuration(tiny_model, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(fps, "FPS_SIZE", (96, 54))
    out = tmp_path / "res" / "fps.json"
    assert main(["bench", "fps", str(tiny_model), "--cameras", "orbit", "--views", "2", "--rounds", "1",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "FPS(K=3) / FPS(GES mode)" in printed and str(out) in printed
    doc = json.loads(out.read_text())
    for key in ("vendor", "renderer", "version"):
        assert isinstance(doc["gl"][key], str) and doc["gl"][key]
    assert doc["model"]["surfels"] == 300 and doc["model"]["gaussians"] == 3000
    assert doc["cameras"]["count"] == 2 and doc["rounds"] == 1
    (res,) = doc["resolutions"]
    assert (res["width"], res["height"]) == (96, 54)
    assert [r["name"] for r in res["configs"]] == CONFIGS
    assert [(r["num_layers"], r["rim_weight"]) for r in res["configs"]] == [(1, 30), (2, 30), (3, 30), (4, 30),
                                                                            (1, 255)]
    for r in res["configs"] + res["dt_read_probe"]:
        assert math.isfinite(r["fps"]) and r["fps"] > 0
        assert len(r["frame_ms_wall"]) == 2 and all(v > 0 for v in r["frame_ms_wall"])
        if doc["timer_queries"] and r["gpu"]:
            assert set(r["gpu"]["passes"]) == {"peel", "blend", "gaussian", "display"}
    ratio = res["analysis"]["ratio_k3_over_ges"]["fps"]
    assert math.isfinite(ratio) and ratio > 0
    assert [r["name"] for r in res["dt_read_probe"]] == ["gaussians K=1", "gaussians K=3", "gaussians K=4"]


def test_bench_fps_times_the_cameras_of_a_matrices_file(tiny_model, tmp_path, monkeypatch):
    monkeypatch.setattr(fps, "FPS_SIZE", (64, 36))
    mats = write_matrices(_cameras()[:1], tmp_path / "cams.txt")
    out = tmp_path / "fps.json"
    assert main(["bench", "fps", str(tiny_model), "--matrices", str(mats), "--rounds", "1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["cameras"]["source"] == "matrices" and doc["cameras"]["count"] == 1
    assert [r["name"] for r in doc["resolutions"][0]["configs"]] == CONFIGS


def test_matrices_round_trip(tmp_path):
    cams = _cameras()
    path = write_matrices(cams, tmp_path / "m.txt")
    back = read_matrices(path, 160, 90)
    assert len(back) == len(cams)
    for a, b in zip(cams, back):
        assert np.abs(a.R - b.R).max() < 1e-6 and np.abs(a.t - b.t).max() < 1e-6
        for k in ("fx", "fy", "cx", "cy", "near", "far"):
            assert abs(getattr(a, k) - getattr(b, k)) < 1e-6 * max(1.0, abs(getattr(a, k))), k
        assert (b.width, b.height) == (160, 90)


def test_matrices_follow_3dgs_conventions(tmp_path):
    """The file holds 3DGS's projection_matrix and world_view_transform, transposed as 3DGS stores
    them; P V maps a world point to the pixel Camera.project gives (GL viewport, centres at i + 0.5)."""
    cam = Camera.look_at([1.0, -3.0, 2.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 250.0, 250.0, 80.0, 45.0, 160, 90)
    nums = np.array(write_matrices([cam], tmp_path / "m.txt").read_text().split(), dtype=float)
    assert nums.size == 32
    proj_t, view_t = nums[:16].reshape(4, 4), nums[16:].reshape(4, 4)
    assert np.allclose(view_t[3, :3], cam.t) and np.allclose(view_t[:3, :3], cam.R.T)  # transposed storage
    P = proj_t.T
    tan_x = math.tan(cam.fov_x / 2)
    n, f = cam.near, cam.far
    assert P[0, 0] == pytest.approx(1 / tan_x) and P[3, 2] == 1.0
    assert P[2, 2] == pytest.approx(f / (f - n)) and P[2, 3] == pytest.approx(-f * n / (f - n))
    X = np.array([[0.3, -0.2, 0.1], [-0.5, 0.4, 0.6]])
    clip = (P @ view_t.T @ np.c_[X, np.ones(2)].T).T
    ndc = clip[:, :2] / clip[:, 3:]
    px = (ndc + 1) * 0.5 * np.array([cam.width, cam.height])
    uv, _ = cam.project(X)
    assert np.abs(px - uv).max() < 1e-9
    P2, V2 = camera_to_matrices(cam)
    assert np.allclose(P2, P) and np.allclose(V2, view_t.T)


@pytest.mark.parametrize("case", ["views", "rounds", "no-model", "missing-model", "no-matrices", "bad-matrices",
                                  "short-matrices"])
def test_bad_options_fail_with_one_line(case, tiny_model, tmp_path, capsys):
    args = ["bench", "fps", str(tiny_model)]
    want = case
    if case == "views":
        args += ["--views", "0"]
    elif case == "rounds":
        args += ["--rounds", "0"]
    elif case == "no-model":
        args = ["bench", "fps"]
        want = "MODEL_OR_RUN"
    elif case == "missing-model":
        args = ["bench", "fps", str(tmp_path / "nothing.ply")]
        want = "nothing.ply"
    elif case == "no-matrices":
        args += ["--matrices", str(tmp_path / "absent.txt")]
        want = "--matrices"
    elif case == "bad-matrices":
        (tmp_path / "bad.txt").write_text("1 2 three\n")
        args += ["--matrices", str(tmp_path / "bad.txt")]
        want = "--matrices"
    else:
        (tmp_path / "short.txt").write_text(" ".join(["1"] * 20) + "\n")
        args += ["--matrices", str(tmp_path / "short.txt")]
        want = "--matrices"
    assert main(args) != 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and want in lines[0]


def test_bench_fps_of_a_run_times_its_test_views_at_both_sizes(tiny_model, tiny_scene, tmp_path, monkeypatch):
    """A run folder whose dataset is there: its test cameras, rescaled to the protocol size and at
    the dataset's own size; the JSON goes to RUN/bench/fps.json by default."""
    import shutil

    monkeypatch.setattr(fps, "FPS_SIZE", (64, 36))
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(tiny_model, run / "model.ply")
    (run / "config.json").write_text(json.dumps({"data": str(tiny_scene)}))
    assert main(["bench", "fps", str(run), "--views", "1", "--rounds", "1"]) == 0
    doc = json.loads((run / "bench" / "fps.json").read_text())
    assert doc["cameras"]["source"] == "test" and doc["cameras"]["count"] == 1
    assert [(r["label"], r["width"], r["height"]) for r in doc["resolutions"]] == [("protocol", 64, 36),
                                                                                   ("dataset", 48, 48)]
