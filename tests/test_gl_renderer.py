"""The real-time OpenGL renderer against the C++ training renderer (parity), peeling of
interleaved and coplanar surfels, self-describing model files, and bad input.

Headless through EGL (Mesa llvmpipe here). Pixel-centre convention shared by both renderers:
image pixel (i, j) is sampled at (i + 0.5, j + 0.5); the GL targets store image row j in
framebuffer row j, so gl_FragCoord.xy is that centre.
"""

from __future__ import annotations

import math
import shutil

import numpy as np
import plyfile
import pytest
import torch

from dpges.data.camera import Camera
from dpges.kernels.composite import RenderOptions, render_dpges
from dpges.render.gl import GLRenderer
from dpges.render.model import open_model
from dpges.render.offline import options_from_settings
from dpges.scene.params import GaussianSet, Model, SurfelSet
from dpges.scene.ply import load_ply, save_ply
from dpges.scene.settings import RenderSettings

MIN_PSNR = 40.0


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2).mean())
    return 100.0 if mse == 0 else -10.0 * math.log10(mse)


def reference(model: Model, settings: RenderSettings, cam: Camera, bg) -> np.ndarray:
    """The C++ training renderer (dpges.kernels) for the same camera and settings."""
    opts = options_from_settings(settings, "cpp")
    out = render_dpges(model.surfels.activated(), model.gaussians.activated(), cam.viewmat(), cam.K_tensor(),
                       cam.width, cam.height, torch.tensor(bg, dtype=torch.float32), opts)
    return out.color.numpy()


@pytest.fixture(scope="module")
def gl():
    """One headless context for the module (each GLRenderer uploads its model into it)."""
    from dpges.render.gl import create_context

    return create_context()


# ---- trained tiny models ---------------------------------------------------------------------


def _test_cameras(tiny_scene, size=96):
    from dpges.data.dataset import load_dataset

    data = load_dataset(tiny_scene, num_random_points=0)
    return [v.camera.resized(size, size) for v in data.test + data.train[:1]], data.background


@pytest.mark.parametrize("layers", [1, 3, 4])
def test_parity_with_training_renderer_full_model(gl, tiny_full_run, tiny_scene, layers):
    opened = open_model(tiny_full_run)
    assert opened.settings_source == "the file" and opened.settings.num_layers == 3
    settings = RenderSettings(num_layers=layers, rim_weight=opened.settings.rim_weight,
                              background=opened.settings.background)
    r = GLRenderer(opened.model, settings, ctx=gl)
    cams, bg = _test_cameras(tiny_scene)
    for cam in cams:
        img = r.render(cam, background=bg)
        ref = reference(opened.model, settings, cam, bg)
        assert img.shape == ref.shape
        assert psnr(img, ref) >= MIN_PSNR, (layers, cam.image_name, psnr(img, ref))
        assert np.abs(img - ref).mean() < 0.01  # not two blank images
    r.release()


def test_parity_ges_mode_model_without_config(gl, tiny_ges_run, tiny_scene, tmp_path):
    """A --mode ges model.ply alone (no config.json beside it) renders as GES mode: 1 layer, w = 255."""
    alone = tmp_path / "alone" / "model.ply"
    alone.parent.mkdir()
    shutil.copy(tiny_ges_run / "model.ply", alone)
    opened = open_model(alone)
    assert opened.run_config == {}
    assert (opened.settings.num_layers, opened.settings.rim_weight) == (1, 255.0)
    r = GLRenderer(opened.model, opened.settings, ctx=gl)
    cams, bg = _test_cameras(tiny_scene)
    for cam in cams:
        img = r.render(cam, background=bg)
        ref = reference(opened.model, opened.settings, cam, bg)
        assert psnr(img, ref) >= MIN_PSNR, psnr(img, ref)
    # the same primitives with the DP-GES settings look different: the settings are really used
    dp = r.render(cams[0], background=bg, num_layers=3, rim_weight=30.0)
    assert psnr(dp, r.render(cams[0], background=bg)) < 60.0
    r.release()


def test_ges_produced_file_renders_as_ges_mode(gl, tiny_full_run, tiny_scene, tmp_path):
    """A file as GES writes it (no dpges comments, no kind column) loads with GES's settings."""
    m = load_ply(tiny_full_run / "model.ply")
    m.gaussians.sb = m.surfels.sb = None  # GES files hold SH colours
    m.settings = None
    tmp = tmp_path / "with_comments.ply"
    save_ply(tmp, m, gaussian_kind_flag=False)
    ply = plyfile.PlyData.read(str(tmp))
    ges_file = tmp_path / "ges_point_cloud.ply"
    plyfile.PlyData([ply["vertex"]], text=False, byte_order="<", comments=[]).write(str(ges_file))
    opened = open_model(ges_file)
    assert opened.settings == RenderSettings.ges()
    r = GLRenderer(opened.model, opened.settings, ctx=gl)
    cams, bg = _test_cameras(tiny_scene)
    img = r.render(cams[0], background=bg)
    assert psnr(img, reference(opened.model, opened.settings, cams[0], bg)) >= MIN_PSNR
    r.release()


# ---- hand-made scenes ------------------------------------------------------------------------


def _camera(w=64, h=64, eye=(0.0, 0.0, -3.0)):
    f = 0.5 * w / math.tan(math.radians(25.0))
    return Camera.look_at(np.array(eye), np.zeros(3), np.array([0.0, -1.0, 0.0]), f, f, w / 2, h / 2, w, h)


def _quat_x(angle):  # rotation about the world x axis, (w, x, y, z)
    return [math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0]


def _surfels(quats, means, scales, colours, eps=0.0):
    n = len(quats)
    s = SurfelSet.empty(n, sh_degree=0)
    s.quats = torch.tensor(quats, dtype=torch.float32)
    s.means = torch.tensor(means, dtype=torch.float32)
    s.log_scales = torch.log(torch.tensor(scales, dtype=torch.float32))
    s.sh = ((torch.tensor(colours, dtype=torch.float32) - 0.5) / 0.28209479177387814)[:, None, :]
    s.eps = torch.full((n,), float(eps))
    return s


def test_interleaved_surfels_show_both_layers_along_their_intersection(gl):
    """Two surfels tilted +-40 degrees about x cross along the line y = z = 0 through the view;
    there each is the first layer on one side and both are present along the line."""
    s = _surfels([_quat_x(math.radians(40)), _quat_x(math.radians(-40))], [[0, 0, 0], [0, 0, 0]],
                 [[0.3, 0.3], [0.3, 0.3]], [[1, 0, 0], [0, 0, 1]])
    model = Model(GaussianSet.empty(0, sh_degree=0, opacity_activation="linear"), s,
                  RenderSettings(background=(0.0, 0.0, 0.0)))
    cam = _camera()
    r = GLRenderer(model, ctx=gl)
    img = r.render(cam)
    _, k1 = r.read_layer(0)
    _, k2 = r.read_layer(1)
    both = (k1[..., 1] > 0) & (k2[..., 1] > 0)
    ids1 = k1[..., 1][both]
    # both surfels are the first layer somewhere (above and below the intersection line) ...
    assert set(np.unique(ids1).astype(int)) == {1, 2}
    # ... and every pixel covered by both has the other one as its second layer
    assert (k2[..., 1][both] != ids1).all()
    assert (k2[..., 2][both] >= k1[..., 2][both]).all()
    # the intersection line (image row through the centre) has two layers all along its width
    rows = np.nonzero(both.any(1))[0]
    assert rows.size > 10
    centre_row = both[cam.height // 2 - 1: cam.height // 2 + 1]
    assert centre_row.any(0).sum() >= 0.5 * both.any(0).sum()
    assert psnr(img, reference(model, model.settings, cam, (0, 0, 0))) >= MIN_PSNR
    r.release()


def test_coplanar_surfels_peel_by_id(gl):
    """Two coplanar overlapping discs: where they overlap, layer 1 is the lower id, layer 2 the other."""
    s = _surfels([[1, 0, 0, 0], [1, 0, 0, 0]], [[-0.1, 0, 0], [0.1, 0, 0]], [[0.2, 0.2], [0.2, 0.2]],
                 [[0, 1, 0], [1, 1, 0]])
    model = Model(GaussianSet.empty(0, sh_degree=0, opacity_activation="linear"), s, RenderSettings())
    cam = _camera()
    r = GLRenderer(model, ctx=gl)
    img = r.render(cam, background=(0, 0, 0))
    _, k1 = r.read_layer(0)
    _, k2 = r.read_layer(1)
    both = (k1[..., 1] > 0) & (k2[..., 1] > 0)
    assert both.sum() > 50
    assert (k1[..., 1][both] == 1).all() and (k2[..., 1][both] == 2).all()
    assert (k1[..., 0][both] == k2[..., 0][both]).all()  # the same depth key: a true tie
    assert psnr(img, reference(model, model.settings, cam, (0, 0, 0))) >= MIN_PSNR
    r.release()


def _gaussians(n, seed=0):
    g = GaussianSet.empty(n, sh_degree=0, opacity_activation="linear")
    gen = torch.Generator().manual_seed(seed)
    g.means = (torch.rand(n, 3, generator=gen) - 0.5) * 1.2
    g.log_scales = torch.log(torch.rand(n, 3, generator=gen) * 0.04 + 0.01)
    g.quats = torch.randn(n, 4, generator=gen)
    g.opacity_raw = torch.rand(n, generator=gen) * 0.9 + 0.05
    g.sh = torch.randn(n, 1, 3, generator=gen)
    return g


def test_sh_degree_3_and_margin_parity(gl):
    """SH degree 3 colours on both kinds and non-zero margins: the packing and the GLSL colour
    and margin paths against the reference."""
    gen = torch.Generator().manual_seed(1)
    s = _surfels([_quat_x(0.3), _quat_x(-0.5), [1, 0, 0, 0]], [[0, 0, 0.2], [0.1, 0.1, 0], [-0.2, 0, -0.1]],
                 [[0.2, 0.3], [0.25, 0.2], [0.15, 0.15]], [[0.8, 0.2, 0.2], [0.2, 0.8, 0.2], [0.2, 0.2, 0.8]], eps=0.05)
    s.sh = torch.cat([s.sh, torch.randn(3, 15, 3, generator=gen) * 0.3], 1)
    g = _gaussians(400)
    g.sh = torch.cat([g.sh, torch.randn(400, 15, 3, generator=gen) * 0.3], 1)
    model = Model(g, s, RenderSettings())
    cam = _camera(96, 80, eye=(0.4, -0.3, -2.5))
    r = GLRenderer(model, ctx=gl)
    for layers in (1, 2, 3, 4):
        st = RenderSettings(num_layers=layers)
        img = r.render(cam, num_layers=layers, background=(1, 1, 1))
        assert psnr(img, reference(model, st, cam, (1, 1, 1))) >= MIN_PSNR, layers
    r.release()


def test_empty_sets_render_what_there_is(gl):
    g = _gaussians(200)
    cam = _camera()
    only_g = Model(g, SurfelSet.empty(0, sh_degree=0), RenderSettings())
    r = GLRenderer(only_g, ctx=gl)
    img = r.render(cam, background=(0, 0, 0))
    assert img.max() > 0.1
    assert psnr(img, reference(only_g, only_g.settings, cam, (0, 0, 0))) >= MIN_PSNR
    only_s = Model(GaussianSet.empty(0, sh_degree=0, opacity_activation="linear"),
                   _surfels([[1, 0, 0, 0]], [[0, 0, 0]], [[0.2, 0.2]], [[1, 1, 1]]), RenderSettings())
    r2 = GLRenderer(only_s, ctx=gl)
    img2 = r2.render(cam, background=(0, 0, 0))
    assert img2.max() > 0.9
    r.release()
    r2.release()


def test_view_modes_change_the_picture(gl):
    s = _surfels([_quat_x(0.2), [1, 0, 0, 0]], [[0, 0, 0], [0.1, 0, 0.3]], [[0.15, 0.15], [0.15, 0.15]],
                 [[1, 0, 0], [0, 0, 1]])
    model = Model(_gaussians(300), s, RenderSettings(background=(1, 1, 1)))
    cam = _camera()
    r = GLRenderer(model, ctx=gl)
    imgs = {m: r.render(cam, mode=m, layer=1) for m in ("all", "surfels", "gaussians", "layer", "transmittance",
                                                          "depth")}
    for a in imgs:
        for b in imgs:
            if a < b:
                assert np.abs(imgs[a] - imgs[b]).max() > 0.05, (a, b)
    t = imgs["transmittance"]
    assert np.allclose(t[..., 0], t[..., 1]) and t.min() < 0.01 and t.max() == 1.0
    r.release()


def test_timer_queries_time_every_pass(gl):
    r = GLRenderer(Model(_gaussians(100), SurfelSet.empty(0, sh_degree=0), RenderSettings()), ctx=gl)
    r.draw(_camera(), timing=True)
    t = r.timing
    assert t is not None
    if t.total_ms is not None:  # drivers without GL_TIME_ELAPSED report None
        assert t.total_ms > 0 and all(v >= 0 for v in (t.peel_ms, t.blend_ms, t.gaussian_ms, t.display_ms))
    r.release()
