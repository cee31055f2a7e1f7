"""The browser viewer in real headless Chromium (Debian's chromium, driven by Playwright with
the system executable; WebGL2 on SwiftShader): it matches the desktop OpenGL renderer, loads
progressively surfels first, round-trips the camera through the URL hash, and says so when a
file is corrupt. A screenshot of the page goes to test-artifacts/ (or $DPGES_TEST_ARTIFACTS).
"""

from __future__ import annotations

import base64
import json
import math
import os
import shutil
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
playwright = pytest.importorskip("playwright.sync_api", reason="playwright not installed (bash scripts/install.sh --test)")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed "
                                                         "(bash scripts/install.sh --test installs it)")

ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SIZE = 96
MIN_PSNR = 35.0


def psnr(a, b) -> float:
    mse = float(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).mean())
    return 100.0 if mse == 0 else -10 * math.log10(mse)


@pytest.fixture(scope="module")
def browser():
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def site(tiny_full_run, tmp_path_factory):
    """An export-web site of the tiny run, with small chunks so that loading is progressive."""
    from dpges.web.export import ExportWebConfig, export_web

    out = tmp_path_factory.mktemp("site")
    r = export_web(ExportWebConfig(model=tiny_full_run, out_dir=out, chunk=64, verify=False))
    return out, r


@pytest.fixture(scope="module")
def camera(tiny_full_run):
    from dpges.data.dataset import load_dataset
    from dpges.render.model import open_model

    opened = open_model(tiny_full_run)
    data = load_dataset(opened.run_config["data"], num_random_points=0)
    return data.test[0].camera.resized(SIZE, SIZE), tuple(data.background)


def _cam_json(cam) -> str:
    return json.dumps({"R": [float(v) for v in cam.R.reshape(-1)], "t": [float(v) for v in cam.t], "fx": cam.fx,
                       "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height})


def _pixels(page) -> np.ndarray:
    raw = base64.b64decode(page.evaluate("dpges.pixels()"))
    w, h = page.evaluate("[document.getElementById('view').width, document.getElementById('view').height]")
    return np.frombuffer(raw, np.uint8).reshape(h, w, 4)[..., :3].astype(np.float64) / 255.0


def _open(browser, url):
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    return page, errors


class _Serving:
    """dpges serve's server in a thread."""

    def __init__(self, model: Path):
        from dpges.web.serve import make_server

        self.server, self.url = make_server(model, "127.0.0.1", 0, quiet=True)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.mark.parametrize("kind", ["ply", "dpweb"])
def test_page_matches_the_desktop_renderer(browser, tiny_full_run, site, camera, kind):
    from dpges.render.gl import GLRenderer
    from dpges.render.model import open_model

    cam, bg = camera
    opened = open_model(tiny_full_run)
    ref = np.clip(GLRenderer(opened.model, opened.settings).render(cam, background=bg), 0, 1)
    model = tiny_full_run / "model.ply" if kind == "ply" else site[0] / "model.dpweb"
    srv = _Serving(model)
    try:
        page, errors = _open(browser, f"{srv.url}?size={SIZE}x{SIZE}")
        ready = page.evaluate("dpges.ready")
        assert "error" not in ready, ready
        assert ready["counts"] == {"surfels": opened.model.num_surfels, "gaussians": opened.model.num_gaussians}
        page.evaluate(f"dpges.setCamera({_cam_json(cam)})")
        img = _pixels(page)
        assert img.shape == ref.shape
        assert psnr(img, ref) >= MIN_PSNR, psnr(img, ref)
        assert img.std() > 0.02  # a picture, not a flat canvas
        assert not errors, errors
        if kind == "dpweb":  # the artefact: the page as a user sees it, model loaded
            art = Path(os.environ.get("DPGES_TEST_ARTIFACTS", "test-artifacts"))
            art.mkdir(parents=True, exist_ok=True)
            page.set_viewport_size({"width": 800, "height": 600})
            page.goto(f"{srv.url}")
            page.evaluate("dpges.ready")
            page.screenshot(path=str(art / "web_viewer.png"))
            assert (art / "web_viewer.png").stat().st_size > 10_000
        page.close()
    finally:
        srv.close()


class _SlowHandler(BaseHTTPRequestHandler):
    """Serves a site, the model at `rate` bytes/s after its first `fast` bytes (a slow network)."""

    files: dict = {}
    model_name = ""
    rate = 20_000
    fast = 0

    def log_message(self, *a):
        pass

    def do_GET(self):
        name = self.path.split("?")[0].lstrip("/") or "index.html"
        f = self.files.get(name)
        if f is None:
            self.send_error(404)
            return
        data = f.data if f.data is not None else f.path.read_bytes()
        self.send_response(200)
        self.send_header("Content-Type", f.content_type)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        try:
            if name != self.model_name:
                self.wfile.write(data)
                return
            self.wfile.write(data[: self.fast])
            self.wfile.flush()
            step = 2048
            for i in range(self.fast, len(data), step):
                self.wfile.write(data[i:i + step])
                self.wfile.flush()
                time.sleep(step / self.rate)
        except (BrokenPipeError, ConnectionResetError):
            pass


def test_progressive_load_draws_surfels_first(browser, site, camera):
    from dpges.web.format import read_dpweb
    from dpges.web.site import site_files

    out, _ = site
    header, surfels, gaussians = read_dpweb(out / "model.dpweb")
    first_gaussian = header["gaussians"]["blocks"][0]["offset"]
    cam, _ = camera
    srv = _Serving(out / "model.dpweb")  # the same file, at full speed: the reference picture
    try:
        page, _ = _open(browser, f"{srv.url}?size={SIZE}x{SIZE}")
        page.evaluate("dpges.ready")
        page.evaluate(f"dpges.setCamera({_cam_json(cam)})")
        final_ref = _pixels(page)
        page.evaluate("dpges.press('2')")  # surfels only
        surfel_ref = _pixels(page)
        page.close()
    finally:
        srv.close()

    class H(_SlowHandler):
        files = site_files(out / "model.dpweb")
        model_name = "model.dpweb"
        fast = first_gaussian + 16  # header and surfels at once, then the Gaussians slowly
        rate = 8_000

    slow = ThreadingHTTPServer(("127.0.0.1", 0), H)
    threading.Thread(target=slow.serve_forever, daemon=True).start()
    try:
        page, errors = _open(browser, f"http://127.0.0.1:{slow.server_address[1]}/?size={SIZE}x{SIZE}")
        got = page.evaluate("dpges.surfelsReady")
        assert got["counts"]["surfels"] == surfels.count
        page.evaluate(f"dpges.setCamera({_cam_json(cam)})")
        mid = _pixels(page)
        st = page.evaluate("dpges.state()")
        assert st["loading"] and st["counts"]["gaussians"] < gaussians.count  # taken before the end
        page.screenshot(path=str(out / "progressive.png"))
        assert mid.std() > 0.02  # not a blank canvas
        # the surfels are drawn (with the Gaussians that arrived): close to the surfel picture
        # and far from the background
        assert np.abs(mid - surfel_ref).mean() < np.abs(mid - mid.reshape(-1, 3)[0]).mean() + 0.2
        done = page.evaluate("dpges.ready")
        assert done["counts"]["gaussians"] == gaussians.count
        page.evaluate(f"dpges.setCamera({_cam_json(cam)})")
        final = _pixels(page)
        assert psnr(final, final_ref) >= 60.0  # nothing re-sorted, nothing order-dependent
        assert not errors, errors
        page.close()
    finally:
        slow.shutdown()
        slow.server_close()


def test_url_hash_camera_round_trips(browser, site):
    out, _ = site
    srv = _Serving(out / "model.dpweb")
    try:
        page, _ = _open(browser, f"{srv.url}?size={SIZE}x{SIZE}")
        page.evaluate("dpges.ready")
        view = "eye=0.3,-2.6,1.1&target=0.01,0.02,-0.03&up=0,0,1&fov=42.5"
        shown = page.evaluate(f"dpges.setView({json.dumps(view)})")
        assert shown == view
        before = _pixels(page)
        page.evaluate("dpges.press('r')")  # a move (here: reset to the start view) updates the hash
        page.wait_for_timeout(400)  # it is written 150 ms after the last change
        url_hash = page.evaluate("location.hash")
        assert url_hash == "#" + page.evaluate("dpges.state()")["hash"] and url_hash != "#" + view
        page2, _ = _open(browser, f"{srv.url}?size={SIZE}x{SIZE}#{view}")
        page2.evaluate("dpges.ready")
        assert page2.evaluate("dpges.state()")["hash"] == view
        assert psnr(_pixels(page2), before) >= 60.0
        page.close()
        page2.close()
    finally:
        srv.close()


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_corrupt_file_shows_an_error(browser, site, tmp_path, damage):
    out, _ = site
    data = (out / "model.dpweb").read_bytes()
    bad = tmp_path / ("model.dpweb" if damage == "truncated" else "model.ply")
    bad.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"ply\nformat ascii 1.0\ngarbage\n" * 3)
    srv = _Serving(bad)
    try:
        page, _ = _open(browser, f"{srv.url}?size={SIZE}x{SIZE}")
        r = page.evaluate("dpges.ready")
        assert "error" in r
        box = page.locator("#error")
        assert box.is_visible()
        text = box.inner_text()
        assert "could not open" in text and ("truncated" in text or "PLY" in text), text
        page.close()
    finally:
        srv.close()


def test_touch_gestures_orbit_and_pinch(browser, site):
    """One finger orbits (the distance to the target is kept), two fingers pinch (it changes)."""
    out, _ = site
    srv = _Serving(out / "model.dpweb")
    try:
        ctx = browser.new_context(has_touch=True, viewport={"width": 400, "height": 300})
        page = ctx.new_page()
        page.goto(f"{srv.url}?size={SIZE}x{SIZE}")
        page.evaluate("dpges.ready")
        page.evaluate("dpges.press('h')")  # the panel sits over the small canvas's corner
        cdp = ctx.new_cdp_session(page)

        def view():
            from urllib.parse import parse_qs

            q = parse_qs(page.evaluate("dpges.state()")["hash"])
            eye = np.array([float(v) for v in q["eye"][0].split(",")])
            target = np.array([float(v) for v in q["target"][0].split(",")])
            return eye, target

        def touch(kind, points):
            cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [
                {"x": x, "y": y, "id": i} for i, (x, y) in enumerate(points)]})

        eye0, target0 = view()
        touch("touchStart", [(40, 40)])
        for x in range(40, 90, 5):
            touch("touchMove", [(x, 40)])
        touch("touchEnd", [])
        eye1, target1 = view()
        assert np.linalg.norm(eye1 - eye0) > 1e-3  # the camera moved
        assert np.allclose(target1, target0, atol=1e-5)  # around the same target
        assert abs(np.linalg.norm(eye1 - target1) - np.linalg.norm(eye0 - target0)) < 1e-3
        touch("touchStart", [(30, 48), (66, 48)])
        for d in range(0, 20, 4):
            touch("touchMove", [(30 - d, 48), (66 + d, 48)])
        touch("touchEnd", [])
        eye2, target2 = view()
        assert np.linalg.norm(eye2 - target2) < 0.9 * np.linalg.norm(eye1 - target1)  # spread fingers: closer
        ctx.close()
    finally:
        srv.close()
