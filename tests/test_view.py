"""dpges view: the camera controller and toggles (pure Python), and the viewer itself in a real
window under Xvfb (a subprocess per run, so GLFW state never touches the test process).

The window tests need ``Xvfb`` (``apt-get install xvfb``; ``scripts/install_system_deps.sh``
installs it) and skip without it; the viewer runs are started together, a few at a time, to keep
the file well under a minute on 2 cores.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import time
import typing
from pathlib import Path

import numpy as np
import pytest
import torch

from dpges.data.camera import Camera
from dpges.render.gl import VIEW_MODES
from dpges.render.offline import model_orbit
from dpges.render.view import NO_DISPLAY, TOGGLE_KEYS, OrbitController, ViewConfig, ViewState, fit_intrinsics

SH_C0 = 0.28209479177387814
SIZE = (320, 240)

# --------------------------------------------------------------------------------------------
# camera controller
# --------------------------------------------------------------------------------------------


def _start_camera(width=SIZE[0], height=SIZE[1]) -> Camera:
    return model_orbit(np.array([0.1, -0.2, 0.3]), 1.0, 1, width, height)[0]


def _controller() -> OrbitController:
    return OrbitController.from_camera(_start_camera(), np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.0, 1.0]), 1.0)


def _dist(c: OrbitController) -> float:
    return float(np.linalg.norm(c.eye - c.target))


def test_start_pose_reproduces_the_start_camera():
    cam = _start_camera()
    got = _controller().camera()
    assert np.allclose(got.R, cam.R, atol=1e-9) and np.allclose(got.t, cam.t, atol=1e-9)
    assert (got.fx, got.fy, got.cx, got.cy, got.width, got.height) == pytest.approx(
        (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height))


def test_orbit_keeps_the_distance_to_the_target_and_grabs_the_model():
    c = _controller()
    d0, target0, eye0, right0 = _dist(c), c.target.copy(), c.eye.copy(), c.R[0].copy()
    c.orbit(80, 0)  # drag right: the camera goes left round the model
    assert _dist(c) == pytest.approx(d0, rel=1e-9)
    assert np.allclose(c.target, target0)
    assert float(np.dot(c.eye - eye0, right0)) < -0.1
    up0 = -c.R[1].copy()
    eye1 = c.eye.copy()
    c.orbit(0, 60)  # drag down: the camera goes up over the model
    assert _dist(c) == pytest.approx(d0, rel=1e-9)
    assert float(np.dot(c.eye - eye1, up0)) > 0.1
    for _ in range(50):  # the pitch stops short of the pole: never flips over
        c.orbit(0, 100)
    assert abs(float(np.dot(c.R[2], c.up))) < math.cos(math.radians(2.0))
    assert _dist(c) == pytest.approx(d0, rel=1e-9)
    assert np.allclose(c.R @ c.R.T, np.eye(3), atol=1e-9)
    cam = c.camera()  # the target stays at the principal point
    uv, z = cam.project(c.target[None])
    assert uv[0] == pytest.approx((cam.cx, cam.cy), abs=1e-6) and z[0] == pytest.approx(d0)


def test_dolly_changes_the_distance_only():
    c = _controller()
    d0, target0, R0 = _dist(c), c.target.copy(), c.R.copy()
    c.dolly(2)
    assert _dist(c) == pytest.approx(d0 * OrbitController.DOLLY_BASE ** 2)
    c.dolly(-3)
    assert _dist(c) == pytest.approx(d0 / OrbitController.DOLLY_BASE)
    assert np.allclose(c.target, target0) and np.allclose(c.R, R0)
    for _ in range(500):
        c.dolly(5)
    assert _dist(c) > 0


def test_pan_moves_eye_and_target_together_under_the_cursor():
    c = _controller()
    cam0 = c.camera()
    eye0, target0, d0 = c.eye.copy(), c.target.copy(), _dist(c)
    c.pan(30, -20)
    shift_eye, shift_target = c.eye - eye0, c.target - target0
    assert np.linalg.norm(shift_eye) > 0 and np.allclose(shift_eye, shift_target)
    assert _dist(c) == pytest.approx(d0) and np.allclose(c.R, cam0.R)
    uv, _ = c.camera().project(target0[None])  # the old target follows the drag
    assert uv[0] == pytest.approx((cam0.cx + 30, cam0.cy - 20), abs=1e-6)


def test_fly_moves_along_the_view_and_up():
    c = _controller()
    eye0, fwd = c.eye.copy(), c.R[2].copy()
    c.fly(1, 0, 0, 0.5)
    assert np.allclose(c.eye - eye0, 0.5 * c.radius * fwd)
    eye1 = c.eye.copy()
    c.fly(0, 0, -1, 0.25)  # Q: down along the scene's up axis
    assert np.allclose(c.eye - eye1, -0.25 * c.radius * c.up)


def test_reset_restores_the_start_pose():
    c = _controller()
    start = c.camera()
    c.orbit(120, -40)
    c.pan(10, 5)
    c.dolly(3)
    c.fly(1, 1, 1, 0.1)
    assert not np.allclose(c.camera().t, start.t)
    c.reset()
    got = c.camera()
    assert np.allclose(got.R, start.R) and np.allclose(got.t, start.t)


def test_fit_intrinsics_keeps_the_field_of_view_and_square_pixels():
    cam = Camera.look_at(np.array([0.0, -3.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]), 66.7, 66.7, 24, 24, 48, 48)
    fx, fy, cx, cy = fit_intrinsics(cam.fx, cam.fy, cam.cx, cam.cy, 48, 48, 640, 480)
    assert fx == pytest.approx(fy) and (cx, cy) == pytest.approx((320, 240))
    assert 2 * math.atan(240 / fy) == pytest.approx(cam.fov_y)  # the limiting axis keeps its fov
    assert 2 * math.atan(320 / fx) > cam.fov_x  # the wider window shows more, unstretched
    c = OrbitController.from_camera(cam, np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0)
    c.resize(640, 480)
    assert c.camera().fy == pytest.approx(fy)


# --------------------------------------------------------------------------------------------
# toggles and the command's options
# --------------------------------------------------------------------------------------------


def test_toggle_keys():
    s = ViewState(num_layers=3, rim_weight=30.0)
    assert [s.press(k) for k in "1234567"] == list(VIEW_MODES) and s.mode == "layers"
    for k in "4]]]":  # the layer stops at K
        s.press(k)
    assert s.layer == 3 and s.mode == "layer"
    ks = []
    for _ in range(4):
        s.press("k")
        ks.append(s.K)
    assert ks == [4, 1, 2, 3]
    s.press("]")
    s.press("g")
    assert (s.K, s.w, s.layer) == (1, 255.0, 1)
    s.press("g")
    assert (s.K, s.w) == (3, 30.0)
    s.press("b")
    assert s.background == (1.0, 1.0, 1.0)
    s.press("b")
    assert s.background == (0.0, 0.0, 0.0)
    assert s.press("r") == "reset view" and s.press("p") == "screenshot" and s.press("x") is None


def test_config_modes_and_help():
    assert typing.get_args(typing.get_type_hints(ViewConfig)["mode"]) == VIEW_MODES
    doc = ViewConfig.__doc__
    for phrase in ("1 all", "2 surfels", "3 Gaussians", "4 one peeled layer", "5 transmittance", "6 depth",
                   "7 layer count", "[ and ]", "K cycles", "G toggles GES", "B white/black", "Esc", "xvfb-run"):
        assert phrase in doc, phrase
    assert set(TOGGLE_KEYS) >= set("1234567[]kgbr")
    with pytest.raises(ValueError, match="unknown key"):
        ViewConfig(Path("m.ply"), keys="2x").validate()
    with pytest.raises(ValueError, match="--frames"):
        ViewConfig(Path("m.ply"), keys="234", frames=2).validate()


def test_frame_time_is_gpu_timed_or_says_it_is_not():
    from dpges.render.gl import FrameTiming
    from dpges.render.view import _Timings

    t = _Timings()
    for ms in (3.0, 1.0, 2.0):
        t.add(FrameTiming(ms, 0.5, 0.25, 0.25), None)
    line, total = t.summary()
    assert total == pytest.approx(3.0) and "GL_TIME_ELAPSED" in line and "peel 2.00" in line  # the median frame
    assert t.summary()[1] is None  # cleared: nothing measured since
    t.add(FrameTiming(None, None, None, None), 7.5)  # a driver without timer queries
    line, total = t.summary()
    assert total == 7.5 and "no GPU timer queries" in line and "glFinish" in line and not t.gpu_timer


# --------------------------------------------------------------------------------------------
# the viewer in a window (Xvfb)
# --------------------------------------------------------------------------------------------


def _display_free(n: int) -> bool:
    return not os.path.exists(f"/tmp/.X11-unix/X{n}") and not os.path.exists(f"/tmp/.X{n}-lock")


@pytest.fixture(scope="module")
def xvfb():
    """DISPLAY of a private Xvfb server (terminated at the end of the module)."""
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb, or bash scripts/install_system_deps.sh)")
    for n in range(90, 160):
        if not _display_free(n):
            continue
        proc = subprocess.Popen([exe, f":{n}", "-screen", "0", "1280x1024x24", "-nolisten", "tcp", "-noreset"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while proc.poll() is None and not os.path.exists(f"/tmp/.X11-unix/X{n}") and time.monotonic() < deadline:
            time.sleep(0.05)
        if proc.poll() is None and os.path.exists(f"/tmp/.X11-unix/X{n}"):
            break
        proc.kill()
        proc.wait()
    else:
        pytest.fail("could not start Xvfb on any display :90..:159")
    yield f":{n}"
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _rgb_sh(rgb, n):
    return ((torch.tensor([rgb], dtype=torch.float32).expand(n, 3) - 0.5) / SH_C0)[:, None, :].clone()


def _quat_z_to(normals: np.ndarray) -> torch.Tensor:
    """(w, x, y, z) quaternions rotating +z onto each unit normal."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, normals)
    q = np.column_stack([1.0 + normals @ z, v])  # the half-way quaternion (1 + z.n, z x n)
    q[q[:, 0] < 1e-6] = (0.0, 1.0, 0.0, 0.0)  # normal = -z
    return torch.tensor(q / np.linalg.norm(q, axis=1, keepdims=True), dtype=torch.float32)


def build_model(n_surfels=300, n_gaussians=300, seed=0):
    """Red surfels on a sphere (left, lower in the default orbit view) and a green Gaussian
    cluster (right, higher): world +y is the image's right, +z its up."""
    from dpges.scene.params import GaussianSet, Model, SurfelSet
    from dpges.scene.settings import RenderSettings

    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(n_surfels, 3, generator=gen)
    d = d / d.norm(dim=1, keepdim=True)
    s = SurfelSet.empty(n_surfels, sh_degree=0)
    s.means = d * 0.45 + torch.tensor([0.0, -0.6, -0.2])
    s.quats = _quat_z_to(d.numpy().astype(np.float64))
    s.log_scales = torch.full((n_surfels, 2), math.log(0.08))
    s.sh = _rgb_sh((0.9, 0.1, 0.1), n_surfels)
    s.eps = torch.full((n_surfels,), 0.01)
    g = GaussianSet.empty(n_gaussians, sh_degree=0, opacity_activation="linear")
    g.means = torch.randn(n_gaussians, 3, generator=gen) * 0.15 + torch.tensor([0.0, 0.6, 0.25])
    g.log_scales = torch.full((n_gaussians, 3), math.log(0.05))
    g.opacity_raw = torch.full((n_gaussians,), 0.9)
    g.sh = _rgb_sh((0.1, 0.9, 0.1), n_gaussians)
    return Model(g, s, RenderSettings(background=(0.0, 0.0, 0.0)))


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    from dpges.scene.ply import save_ply

    path = tmp_path_factory.mktemp("view") / "model.ply"
    save_ply(path, build_model())
    return path


def _env(display: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("WAYLAND_DISPLAY", "XDG_SESSION_TYPE", "DPGES_DEBUG")}
    env.update(DISPLAY=display, PYGLFW_LIBRARY_VARIANT="x11")
    return env


def _run_all(jobs: dict[str, tuple[list[str], dict]], parallel: int = 3, timeout: float = 150.0) -> dict:
    """Run ``python -m dpges view ARGS`` per job, ``parallel`` at a time; name -> CompletedProcess."""
    pending = list(jobs.items())
    running: dict[str, subprocess.Popen] = {}
    started: dict[str, float] = {}
    done: dict[str, subprocess.CompletedProcess] = {}
    while pending or running:
        while pending and len(running) < parallel:
            name, (args, env) = pending.pop(0)
            running[name] = subprocess.Popen([sys.executable, "-m", "dpges", "view", *args], env=env,
                                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            started[name] = time.monotonic()
        for name, p in list(running.items()):
            if p.poll() is not None or time.monotonic() - started[name] > timeout:
                if p.poll() is None:
                    p.kill()
                out, err = p.communicate()
                done[name] = subprocess.CompletedProcess(p.args, p.returncode, out, err)
                del running[name]
        time.sleep(0.05)
    return done


@pytest.fixture(scope="module")
def runs(xvfb, model_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("shots")
    no_display = next(f":{n}" for n in range(250, 400) if _display_free(n))
    window = ["--width", str(SIZE[0]), "--height", str(SIZE[1]), "--frames", "3"]
    jobs = {name: ([str(model_path), *window, "--screenshot", str(out / f"{name}.png"), *extra], _env(xvfb))
            for name, extra in (("hud", []), ("all", ["--no-hud"]), ("surfels", ["--no-hud", "--keys", "2"]),
                                ("gaussians", ["--no-hud", "--keys", "3"]),
                                ("transmittance", ["--no-hud", "--keys", "5"]))}
    jobs["missing"] = ([str(out / "missing.ply"), *window], _env(xvfb))
    jobs["no_display"] = ([str(model_path), *window], _env(no_display))
    results = _run_all(jobs)
    images = {}
    for name in ("hud", "all", "surfels", "gaussians", "transmittance"):
        r = results[name]
        assert r.returncode == 0, f"{name}: exit {r.returncode}\n{r.stdout}\n{r.stderr}"
        png = out / f"{name}.png"
        assert png.exists(), f"{name}: no screenshot\n{r.stdout}"
        from PIL import Image

        with Image.open(png) as im:
            assert im.size == SIZE and im.mode == "RGB"
            images[name] = np.asarray(im).astype(np.float32) / 255.0
    return results, images


def _red(img):
    return (img[..., 0] > 0.45) & (img[..., 1] < 0.25) & (img[..., 2] < 0.25)


def _green(img):
    return (img[..., 1] > 0.45) & (img[..., 0] < 0.35) & (img[..., 2] < 0.35)


def test_viewer_draws_the_model_right_side_up(runs):
    results, images = runs
    img = images["all"]
    assert (img.max(-1) > 0.05).mean() > 0.05  # far from a flat black background
    red, green = _red(img), _green(img)
    assert red.mean() > 0.01 and green.mean() > 0.01
    (ry, rx), (gy, gx) = (np.argwhere(m).mean(0) for m in (red, green))
    assert gx > rx + 40 and gy < ry - 5  # world +y is right and +z up: not mirrored, not upside down
    assert "frame(s) at 320x240" in results["all"].stdout
    assert "GL_TIME_ELAPSED" in results["all"].stdout or "wall" in results["all"].stdout


def test_toggles_change_the_picture(runs):
    _, images = runs
    s, g, a = images["surfels"], images["gaussians"], images["all"]
    assert _red(s).mean() > 0.01 and _green(s).mean() < 0.001
    assert _green(g).mean() > 0.01 and _red(g).mean() < 0.001
    for x, y in ((s, g), (s, a), (g, a)):
        assert np.abs(x - y).max(-1).mean() > 0.02
    t = images["transmittance"]
    assert np.abs(t[..., 0] - t[..., 1]).max() <= 1 / 255 and np.abs(t[..., 0] - t[..., 2]).max() <= 1 / 255
    assert t[..., 0].max() > 0.95 and t[..., 0].min() < 0.5  # T = 1 off the model, lower behind surfels


def test_overlay_is_drawn(runs):
    results, images = runs
    hud, plain = images["hud"], images["all"]
    white = hud.min(-1) > 0.8  # text; the model has no white
    assert white[:60, :160].sum() > 30 and not (plain.min(-1) > 0.8).any()
    assert np.abs(hud - plain).max(-1)[:60, :160].mean() > 0.05


def _one_clean_line(r: subprocess.CompletedProcess) -> str:
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_missing_model_is_one_line(runs):
    results, _ = runs
    line = _one_clean_line(results["missing"])
    assert "missing.ply: no such file" in line


def test_no_display_says_how_to_run_headless(runs):
    results, _ = runs
    line = _one_clean_line(results["no_display"])
    assert NO_DISPLAY in line
