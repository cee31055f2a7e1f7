"""`dpges render --renderer gl` and `dpges eval --renderer gl` as a user runs them, and the
one-line errors for bad model files and a machine without OpenGL."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from dpges.cli import main


def _fails_cleanly(capsys, argv, *needles):
    code = main(argv)
    err = capsys.readouterr().err
    assert code != 0, err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_render_gl_test_views_and_orbit_gif(tiny_full_run, tmp_path, capsys):
    assert main(["render", str(tiny_full_run), str(tmp_path / "frames"), "--renderer", "gl", "--cameras", "test"]) == 0
    pngs = sorted((tmp_path / "frames").glob("*.png"))
    assert len(pngs) == 2
    img = np.asarray(Image.open(pngs[0]))
    assert img.shape == (48, 48, 3) and img.std() > 5
    # the same views with the differentiable renderer: the same pictures up to 8-bit rounding
    assert main(["render", str(tiny_full_run), str(tmp_path / "ref"), "--cameras", "test"]) == 0
    ref = np.asarray(Image.open(tmp_path / "ref" / pngs[0].name)).astype(int)
    assert np.abs(ref - img.astype(int)).max() <= 2
    # a model.ply alone (no dataset known): an orbit around the model
    gif = tmp_path / "orbit.gif"
    ply_alone = tmp_path / "alone.ply"
    ply_alone.write_bytes((tiny_full_run / "model.ply").read_bytes())
    assert main(["render", str(ply_alone), str(gif), "--renderer", "gl", "--frames", "3", "--width", "64",
                 "--height", "48"]) == 0
    frames = Image.open(gif)
    assert frames.n_frames == 3 and frames.size == (64, 48)


def test_eval_gl_scores_8bit_images_and_names_the_renderer(tiny_full_run, capsys):
    assert main(["eval", str(tiny_full_run), "--renderer", "gl", "--no-lpips"]) == 0
    gl = json.loads((tiny_full_run / "eval" / "metrics.json").read_text())
    assert gl["renderer"].startswith("gl (OpenGL") and "8-bit" in gl["renderer"]
    assert gl["render_settings"]["num_layers"] == 3
    assert main(["eval", str(tiny_full_run), "--no-lpips"]) == 0
    ref = json.loads((tiny_full_run / "eval" / "metrics.json").read_text())
    assert ref["renderer"].startswith("dpges.kernels")
    assert gl["num_views"] == ref["num_views"] == 2
    assert abs(gl["psnr"] - ref["psnr"]) < 0.1  # 8-bit rounding only


def test_bad_model_files(tmp_path, capsys, tiny_full_run):
    out = str(tmp_path / "o")
    _fails_cleanly(capsys, ["render", str(tmp_path / "missing.ply"), out, "--renderer", "gl"], "missing.ply")
    (tmp_path / "text.ply").write_text("hello, not a ply\n")
    _fails_cleanly(capsys, ["render", str(tmp_path / "text.ply"), out, "--renderer", "gl"], "text.ply")
    data = (tiny_full_run / "model.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    _fails_cleanly(capsys, ["render", str(tmp_path / "cut.ply"), out, "--renderer", "gl"], "cut.ply")
    # a PLY without the splat properties (a plain point cloud)
    import plyfile

    pts = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(pts, "vertex")]).write(str(tmp_path / "points.ply"))
    _fails_cleanly(capsys, ["render", str(tmp_path / "points.ply"), out, "--renderer", "gl"], "points.ply", "lacks")
    # a model with no primitives at all
    from dpges.scene.params import Model
    from dpges.scene.ply import save_ply

    save_ply(tmp_path / "empty.ply", Model())
    _fails_cleanly(capsys, ["render", str(tmp_path / "empty.ply"), out, "--renderer", "gl"], "no primitives")
    assert not (tmp_path / "o").exists()  # nothing written for a model that cannot render


def test_bad_render_options_fail_before_work(tmp_path, capsys, tiny_full_run):
    run = str(tiny_full_run)
    _fails_cleanly(capsys, ["render", run, str(tmp_path / "x.avi"), "--renderer", "gl"], "x.avi", ".gif")
    _fails_cleanly(capsys, ["render", run, str(tmp_path / "y.gif"), "--fps", "0"], "--fps")
    _fails_cleanly(capsys, ["render", run, str(tmp_path / "z.gif"), "--frames", "0"], "--frames")
    assert not list(tmp_path.iterdir())


def test_no_gl_context_names_the_packages(tmp_path, capsys, monkeypatch, tiny_full_run):
    import dpges.gl.context as ctxmod

    def no_egl(require=330):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(ctxmod, "create_headless_context", no_egl)
    line = _fails_cleanly(capsys, ["render", str(tiny_full_run), str(tmp_path / "o"), "--renderer", "gl"],
                          "apt-get install", "libegl1")
    assert "eglGetDisplay failed" in line
