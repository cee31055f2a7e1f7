"""Real-capture input from the command line: automatic undistortion, the layouts people have
(COLMAP binary/text, LLFF poses_bounds.npy, Nerfstudio transforms.json), reader options
(--images, --resolution, --test-every, --background) saved in config.json and used by eval and
render, and clear errors for broken input. Every scene is made by the test itself."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import pycolmap  # after PIL (see dpges.data.colmap_reader)

from dpges.data import Camera, DatasetError, load_dataset

W, H = 40, 30


def _cams(n: int, w: int = W, h: int = H, f: float = 36.0) -> list[Camera]:
    """Cameras on an arc looking at the origin; SIMPLE_PINHOLE intrinsics with the principal point
    at the image centre (what every layout can express)."""
    out = []
    for k in range(n):
        a = 0.25 * k
        out.append(Camera.look_at([4 * math.sin(a), -4 * math.cos(a), 1.0 + 0.05 * k], [0, 0, 0.2], [0, 0, 1],
                                  f, f, w / 2, h / 2, w, h))
    return out


def _write_images(folder: Path, names: list[str], w: int, h: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for k, n in enumerate(names):
        img = np.random.default_rng(k).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
        Image.fromarray(img).save(folder / n)


def _colmap_model(cams: list[Camera], names: list[str], model: str, params_of, points=None,
                  shared: bool = False) -> "pycolmap.Reconstruction":
    """One camera per image (``params_of(cam)``; one for all when ``shared``), poses from ``cams``,
    optional (xyz, rgb) points."""
    rec = pycolmap.Reconstruction()
    for i, (name, cam) in enumerate(zip(names, cams)):
        cid = 1 if shared else i + 1
        if not rec.exists_camera(cid):
            rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=cid, model=model, width=cam.width,
                                                            height=cam.height, params=params_of(cam)))
        q, t = cam.to_colmap()
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), t)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=cid, image_id=i + 1), pose)
    if points is not None:
        for xyz, rgb in zip(*points):
            rec.add_point3D(np.asarray(xyz, np.float64), pycolmap.Track(), np.asarray(rgb, np.uint8))
    return rec


def _points(n: int = 30):
    rng = np.random.default_rng(1)
    return rng.uniform(-0.5, 0.5, (n, 3)), rng.integers(0, 256, (n, 3))


def _write_colmap(root: Path, cams, names, *, text=False, flat=False, model="SIMPLE_PINHOLE", params_of=None,
                  images=True):
    params_of = params_of or (lambda c: [c.fx, c.cx, c.cy])
    rec = _colmap_model(cams, names, model, params_of, _points())
    d = root / "sparse" if flat else root / "sparse" / "0"
    d.mkdir(parents=True)
    (rec.write_text if text else rec.write)(str(d))
    if images:
        _write_images(root / "images", names, cams[0].width, cams[0].height)
    return rec


def _write_llff(root: Path, cams, names, disk_size=None):
    rows = []
    for c in cams:
        M = c.camera_to_world()  # columns: right, down, forward (OpenCV)
        R = np.stack([M[:3, 1], M[:3, 0], -M[:3, 2]], 1)  # LLFF: down, right, backwards
        P = np.concatenate([R, M[:3, 3:4], np.array([[c.height], [c.width], [c.fx]])], 1)
        rows.append(np.concatenate([P.reshape(-1), [0.5, 8.0]]))
    root.mkdir(parents=True)
    np.save(root / "poses_bounds.npy", np.array(rows))
    w, h = disk_size or (cams[0].width, cams[0].height)
    _write_images(root / "images", names, w, h)


def _write_nerfstudio(root: Path, cams, names, *, per_frame=True, extra=None):
    frames = []
    for k, (c, n) in enumerate(zip(cams, names)):
        fr = {"file_path": f"images/{n}", "transform_matrix": c.to_nerf_synthetic().tolist()}
        if per_frame and k % 2:  # per-frame intrinsics on every other frame, the scene's on the rest
            fr.update(fl_x=c.fx, fl_y=c.fy, cx=c.cx, cy=c.cy, w=c.width, h=c.height)
        frames.append(fr)
    c = cams[0]
    meta = {"camera_model": "OPENCV", "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width,
            "h": c.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames[::-1]}
    meta.update(extra or {})
    root.mkdir(parents=True, exist_ok=True)
    (root / "transforms.json").write_text(json.dumps(meta))
    _write_images(root / "images", names, c.width, c.height)


NAMES = [f"frame_{k:03d}.png" for k in range(10)]


def _same_cameras(a, b, tol=1e-6):
    assert [v.camera.image_name.split("/")[-1] for v in a] == [v.camera.image_name.split("/")[-1] for v in b]
    for va, vb in zip(a, b):
        ca, cb = va.camera, vb.camera
        np.testing.assert_allclose(ca.R, cb.R, atol=tol)
        np.testing.assert_allclose(ca.t, cb.t, atol=tol)
        np.testing.assert_allclose([ca.fx, ca.fy, ca.cx, ca.cy], [cb.fx, cb.fy, cb.cx, cb.cy], atol=tol)
        assert (ca.width, ca.height) == (cb.width, cb.height)


def test_layouts_load_identical_cameras(tmp_path):
    """COLMAP binary (sparse/0), COLMAP text (flat sparse/), LLFF and Nerfstudio of the same cameras."""
    cams = _cams(10)
    _write_colmap(tmp_path / "bin", cams, NAMES)
    _write_colmap(tmp_path / "txt", cams, NAMES, text=True, flat=True)
    _write_llff(tmp_path / "llff", cams, NAMES)
    _write_nerfstudio(tmp_path / "ns", cams, NAMES)
    scenes = {k: load_dataset(tmp_path / k, test_every=4, num_random_points=50) for k in ("bin", "txt", "llff", "ns")}
    assert [s.kind for s in scenes.values()] == ["colmap", "colmap", "llff", "nerfstudio"]
    ref = scenes["bin"]
    assert (len(ref.train), len(ref.test)) == (7, 3)
    for s in scenes.values():
        assert not s.bounded and s.background == (0.0, 0.0, 0.0)
        _same_cameras(ref.train, s.train)
        _same_cameras(ref.test, s.test)
        assert s.scene_extent == pytest.approx(ref.scene_extent, rel=1e-9)
        assert [v.image_path.name for v in s.views] == [v.image_path.name for v in ref.views]
    # The truth, too (and the cameras see what they were made to see).
    by_name = dict(zip(NAMES, cams))
    for v in ref.views:
        np.testing.assert_allclose(v.camera.R, by_name[v.camera.image_name].R, atol=1e-9)
    # LLFF and Nerfstudio ship no SfM cloud here: random points inside the views' frusta.
    for k in ("llff", "ns"):
        pts = scenes[k].points
        assert pts.shape == (50, 3)
        cam = scenes[k].train[0].camera
        _, z = cam.project(pts.astype(np.float64))
        assert np.isfinite(pts).all() and (z > -10).all()


def test_llff_images_n_and_nerfstudio_points_and_masks(tmp_path):
    cams = _cams(6)
    _write_llff(tmp_path / "llff", cams, NAMES[:6])
    _write_images(tmp_path / "llff" / "images_2", NAMES[:6], W // 2, H // 2)
    s = load_dataset(tmp_path / "llff", images="images_2", test_every=0, num_random_points=10)
    c = s.train[0].camera
    assert s.train[0].image_path.parent.name == "images_2"
    assert (c.width, c.height, c.fx, c.cx) == pytest.approx((W // 2, H // 2, cams[0].fx / 2, W / 4))
    # Frustum points lie between the near and far bounds of some view (0.5 .. 8).
    assert s.points.shape == (10, 3)

    root = tmp_path / "ns"
    from dpges.data.synth.files import write_ply

    xyz, rgb = _points(12)
    write_ply(root / "sparse_pc.ply", xyz.astype(np.float32), rgb.astype(np.uint8), np.zeros((12, 3), np.float32))
    _write_nerfstudio(root, cams, NAMES[:6], extra={"ply_file_path": "sparse_pc.ply"})
    meta = json.loads((root / "transforms.json").read_text())
    (root / "masks").mkdir()
    mask = np.full((H, W), 255, np.uint8)
    mask[:, : W // 2] = 0  # the left half is not part of the scene
    for fr in meta["frames"]:
        name = Path(fr["file_path"]).name
        Image.fromarray(mask).save(root / "masks" / name)
        fr["mask_path"] = f"masks/{name}"
    (root / "transforms.json").write_text(json.dumps(meta))
    s = load_dataset(root, test_every=0, background="white")
    np.testing.assert_allclose(s.points, xyz, atol=1e-6)
    np.testing.assert_allclose(s.colors, rgb / 255, atol=1e-6)
    v = s.train[0]
    img = s.image(v).numpy()
    ref = np.asarray(Image.open(v.image_path), np.float32) / 255
    np.testing.assert_allclose(img[:, : W // 2], 1.0)  # masked: the background colour
    np.testing.assert_allclose(img[:, W // 2:], ref[:, W // 2:], atol=1e-6)


# ---------------------------------------------------------------------------- undistortion
def _srad(c):
    return [c.fx, c.cx, c.cy, 0.08]


def test_undistortion_is_cached_checked_and_atomic(tmp_path, capfd, monkeypatch):
    root = tmp_path / "s"
    cams = _cams(6)
    _write_colmap(root, cams, NAMES[:6], model="SIMPLE_RADIAL", params_of=_srad)
    s = load_dataset(root, test_every=0)
    err = capfd.readouterr().err
    cache = root / "undistorted"
    assert f"undistorting 6 image(s) (SIMPLE_RADIAL -> PINHOLE) into {cache}" in err and err.count("\n") == 1
    assert s.root == cache and all(v.image_path.parent == cache / "images" for v in s.train)
    c = s.train[0].camera
    assert (c.width, c.height) != (W, H) or c.fx != cams[0].fx  # really resampled
    assert json.loads((cache / "source.json").read_text())["num_images"] == 6
    stamp = (cache / "source.json").stat().st_mtime_ns
    # Reused as long as the source is unchanged.
    s2 = load_dataset(root, test_every=0)
    assert "using the undistorted copy in" in capfd.readouterr().err
    assert (cache / "source.json").stat().st_mtime_ns == stamp
    _same_cameras(s.train, s2.train, tol=0)
    # A changed model is redone, not reused.
    shutil.rmtree(root / "sparse")
    _write_colmap(root, cams, NAMES[:6], model="SIMPLE_RADIAL", params_of=lambda c: [c.fx, c.cx, c.cy, 0.2],
                  images=False)
    s3 = load_dataset(root, test_every=0)
    assert "(the source changed since the last copy)" in capfd.readouterr().err
    c1, c3 = s.train[0].camera, s3.train[0].camera
    assert (c3.width, c3.height, c3.fx) != (c1.width, c1.height, c1.fx)
    # Changed images too.
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(root / "images" / NAMES[0])
    load_dataset(root, test_every=0)
    assert "source changed" in capfd.readouterr().err
    assert not list(root.glob(".undistorted.*"))  # no temp folders left behind
    # A failure leaves the old complete copy alone and no partial one.
    Image.fromarray(np.ones((H, W, 3), np.uint8)).save(root / "images" / NAMES[0])

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(pycolmap, "undistort_images", boom)
    with pytest.raises(DatasetError, match=r"undistorting into .*undistorted failed: disk full"):
        load_dataset(root, test_every=0)
    assert (cache / "source.json").is_file() and not list(root.glob(".undistorted.*"))
    monkeypatch.undo()
    # A folder named by the user; a non-dpges folder there is refused, not overwritten.
    other = tmp_path / "mine"
    load_dataset(root, test_every=0, undistort_dir=other)
    assert (other / "sparse" / "0").is_dir()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("x")
    with pytest.raises(DatasetError, match=r"foreign exists and is not a dpges undistorted copy"):
        load_dataset(root, test_every=0, undistort_dir=foreign)
    # never keeps the refusal
    with pytest.raises(DatasetError, match=r"SIMPLE_RADIAL with lens distortion"):
        load_dataset(root, undistort="never")


def test_undistortion_of_downscaled_images_and_nerfstudio_distortion(tmp_path):
    """A model made for 2x larger photos with the files on disk at half size (the real captures'
    case) is rescaled before undistorting; Nerfstudio OPENCV coefficients are undistorted too."""
    big = _cams(4, 2 * W, 2 * H, f=72.0)
    root = tmp_path / "s"
    _write_colmap(root, big, NAMES[:4], model="SIMPLE_RADIAL", params_of=_srad, images=False)
    _write_images(root / "images", NAMES[:4], W, H)
    s = load_dataset(root, test_every=0)
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    small = rec.cameras[1]
    small.rescale(W, H)
    c = s.train[0].camera
    assert max(c.width, c.height) <= max(W, H) + 2  # undistorted at the files' size, not the model's
    # The undistorted camera maps the image centre ray like the distorted one.
    ray = small.cam_from_img(np.array([[c.cx * W / c.width, c.cy * H / c.height]]))
    np.testing.assert_allclose(ray, [[0.0, 0.0]], atol=2e-2)

    ns = tmp_path / "ns"
    cams = _cams(4)
    _write_nerfstudio(ns, cams, NAMES[:4], per_frame=False, extra={"k1": 0.05, "p1": 0.001})
    s = load_dataset(ns, test_every=0, num_random_points=10)
    assert all(v.image_path.is_relative_to(ns / "undistorted") for v in s.train)
    np.testing.assert_allclose(s.train[1].camera.R, cams[1].R, atol=1e-9)
    urec = pycolmap.Reconstruction(str(ns / "undistorted" / "sparse" / "0"))
    assert {c.model.name for c in urec.cameras.values()} == {"PINHOLE"}


# ---------------------------------------------------------------------------- distorted training
def _texture(p: np.ndarray) -> np.ndarray:
    """(N, 2) plane points -> (N, 3) colours: smooth stripes a few pixels wide in the views."""
    x, y = p[:, 0], p[:, 1]
    return np.stack([0.5 + 0.4 * np.sin(9 * x + 1) * np.cos(7 * y), 0.5 + 0.4 * np.sin(5 * x - 6 * y),
                     0.5 + 0.4 * np.cos(11 * y + 3 * x)], -1)


def _plane_cams(n: int, w: int = 48, h: int = 40) -> list[Camera]:
    """A wide lens (80 degrees horizontal) looking down at the textured plane z = 0, which fills
    every view; centres on a circle."""
    f = 0.5 * w / math.tan(0.7)
    return [Camera.look_at([1.2 * math.cos(a), 1.2 * math.sin(a), 3.0], [0.1 * math.sin(a), 0, 0], [0, 0, 1],
                           f, f, w / 2, h / 2, w, h) for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]


def _plane_image(cam: Camera, lens=None, samples: int = 4) -> np.ndarray:
    """(H, W, 3) float image of the plane seen by ``cam``'s pose through ``lens`` (a pycolmap
    camera whose cam_from_img undoes its distortion) or, without one, ``cam``'s pinhole: rays of
    samples x samples sub-pixels, box-averaged."""
    w, h = cam.width * samples, cam.height * samples
    ii, jj = np.meshgrid(np.arange(w), np.arange(h))
    uv = np.stack([(ii + 0.5) / samples, (jj + 0.5) / samples], -1).reshape(-1, 2)
    if lens is not None:
        xy = np.asarray(lens.cam_from_img(uv))
    else:
        xy = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy], -1)
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ cam.R  # world ray directions (R^T x)
    C = cam.center
    t = -C[2] / d[:, 2]
    assert (t > 0).all(), "the plane must fill the view"
    col = _texture(C[:2] + t[:, None] * d[:, :2]).reshape(h, w, 3)
    return col.reshape(cam.height, samples, cam.width, samples, 3).mean((1, 3))


def _lens_scene(root: Path, cams, model, params_of, declare=None) -> None:
    """A COLMAP scene of the plane whose images were recorded through the lens ``model``
    (``params_of``), with SfM-like points on the plane; ``declare`` writes another model into
    sparse/0 (the distortion ignored)."""
    names = [f"view_{k:02d}.png" for k in range(len(cams))]
    rng = np.random.default_rng(0)
    xy = rng.uniform(-2.5, 2.5, (1500, 2))
    pts = (np.concatenate([xy, np.zeros((len(xy), 1))], 1), np.round(_texture(xy) * 255))
    rec = _colmap_model(cams, names, model, params_of, pts)
    (root / "images").mkdir(parents=True)
    for i, (name, cam) in enumerate(zip(names, cams)):
        img = _plane_image(cam, rec.cameras[i + 1])
        Image.fromarray(np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)).save(root / "images" / name)
    if declare is not None:
        rec = _colmap_model(cams, names, *declare, pts)
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write(str(root / "sparse" / "0"))


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10 * np.log10(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


PINHOLE = ("PINHOLE", lambda c: [c.fx, c.fy, c.cx, c.cy])
LENSES = {
    "simple_radial": ("SIMPLE_RADIAL", lambda c: [c.fx, c.cx, c.cy, 0.15]),
    "opencv": ("OPENCV", lambda c: [c.fx, c.fy, c.cx, c.cy, 0.12, 0.02, 0.002, -0.002]),
}


def test_undistorted_images_match_pinhole_renders(tmp_path):
    """The undistorted copy is what a pinhole camera with the copy's intrinsics sees: each image
    equals the plane rendered at that camera (up to resampling blur), far better than the
    distorted image taken as pinhole (what skipping undistortion would train on)."""
    cams = _plane_cams(3)
    for key, (model, params_of) in LENSES.items():
        root = tmp_path / key
        _lens_scene(root, cams, model, params_of)
        scene = load_dataset(root, test_every=0)
        for v, cam in zip(scene.train, cams):
            c = v.camera
            np.testing.assert_allclose(c.R, cam.R, atol=1e-9)
            # crop 1 px: the undistorter samples its border pixels from the image edge
            good = _psnr(scene.image(v).numpy()[1:-1, 1:-1], _plane_image(c)[1:-1, 1:-1])
            raw = np.asarray(Image.open(root / "images" / v.image_path.name), np.float32) / 255
            bad = _psnr(raw, _plane_image(cam))  # the distorted file read as the pinhole camera
            assert good > 28.0 and good > bad + 10.0, (key, v.name, good, bad)


def _synth_views(tmp_path: Path, samples: int):
    """The built-in synthetic scene's 12 views: cameras and pinhole renders at ``samples`` x the
    size (premultiplied over black), and SfM-like points (its surface samples, grey)."""
    from dpges.data.synth import SynthConfig, plan_scene
    from dpges.data.synth.render import SceneRenderer

    sc = plan_scene(SynthConfig(out_dir=tmp_path / "unused", width=48, height=40, num_train=10, num_test=2, seed=3,
                                num_points=3000))
    cams = sc.train + sc.test
    with SceneRenderer(sc.layout) as r:
        renders = [r.render_color(c.resized(c.width * samples, c.height * samples), 1)[0] for c in cams]
    return cams, renders, (sc.points[::10], np.full((len(sc.points[::10]), 3), 128))


def _through_lens(render: np.ndarray, cam: Camera, lens, samples: int) -> np.ndarray:
    """(H, W, 3) uint8: what ``lens`` records of a pinhole render made at ``samples`` x ``cam``'s
    size: sub-pixels traced through the lens (cam_from_img) into the render (bilinear), box-averaged."""
    w, h = cam.width * samples, cam.height * samples
    ii, jj = np.meshgrid(np.arange(w), np.arange(h))
    xy = np.asarray(lens.cam_from_img(np.stack([(ii + 0.5) / samples, (jj + 0.5) / samples], -1).reshape(-1, 2)))
    grid = np.stack([(cam.fx * xy[:, 0] + cam.cx) / cam.width * 2 - 1, (cam.fy * xy[:, 1] + cam.cy) / cam.height * 2 - 1], -1)
    src = torch.from_numpy(render).permute(2, 0, 1)[None]
    out = torch.nn.functional.grid_sample(src, torch.tensor(grid, dtype=torch.float32).reshape(1, h, w, 2),
                                          mode="bilinear", padding_mode="border", align_corners=False)
    out = torch.nn.functional.avg_pool2d(out, samples)[0].permute(1, 2, 0).numpy()
    return np.clip(out * 255 + 0.5, 0, 255).astype(np.uint8)


def test_distorted_scene_trains_like_the_undistorted_one(tmp_path):
    """SIMPLE_RADIAL and OPENCV distortion applied to the images of the synthetic scene: `train`
    undistorts them automatically, and the model scores within 0.5 dB of the model trained on
    the same scene written undistorted, both scored on the undistorted scene's test views (the
    same pixels). (At this tiny training's quality, ~19 dB, ignoring a distortion of this size
    costs less than 0.5 dB too; test_undistorted_images_match_pinhole_renders checks that the
    undistorted images are the right ones.)"""
    from dpges.eval.evaluate import EvalConfig, evaluate
    from dpges.train.config import TrainConfig
    from dpges.train.pipeline import train

    samples = 4
    cams, renders, pts = _synth_views(tmp_path, samples)
    names = [f"view_{k:02d}.png" for k in range(len(cams))]
    lenses = {"pinhole": PINHOLE,
              "simple_radial": ("SIMPLE_RADIAL", lambda c: [c.fx, c.cx, c.cy, 0.25]),
              "opencv": ("OPENCV", lambda c: [c.fx, c.fy, c.cx, c.cy, 0.2, 0.05, 0.002, -0.002])}
    psnr = {}
    for key, (model, params_of) in lenses.items():
        root = tmp_path / key
        rec = _colmap_model(cams, names, model, params_of, pts)
        (root / "images").mkdir(parents=True)
        for i, (name, cam, render) in enumerate(zip(names, cams, renders)):
            Image.fromarray(_through_lens(render, cam, rec.cameras[i + 1], samples)).save(root / "images" / name)
        (root / "sparse" / "0").mkdir(parents=True)
        rec.write(str(root / "sparse" / "0"))
        run = tmp_path / f"run_{key}"
        summary = train(TrainConfig(data=root, out=run, preset="tiny", iters_a=300, iters_b=40, iters_c=80,
                                    budget=2000, threads=2, test_every=4), progress=False)
        assert summary["finished"]
        res = evaluate(EvalConfig(run_dir=run, data=tmp_path / "pinhole", lpips=False, save_images=False),
                       progress=False)
        assert res["num_views"] == 3
        psnr[key] = res["psnr"]
        assert (root / "undistorted" / "source.json").is_file() == (key != "pinhole")
    assert psnr["pinhole"] > 17.0, psnr  # it learned the scene (a black image scores ~13 dB)
    for key in ("simple_radial", "opencv"):
        assert abs(psnr[key] - psnr["pinhole"]) <= 0.5, psnr


# ---------------------------------------------------------------------------- options round trip
def test_reader_options_round_trip_through_config_and_eval_render(tmp_path, tiny_scene_colmap):
    from dpges.cli import main

    root = tiny_scene_colmap
    run = tmp_path / "run"
    rc = main(["train", str(root), str(run), "--preset", "tiny", "--iters-a", "200", "--iters-b", "20",
               "--iters-c", "20", "--threads", "2", "--images", "images_2", "--resolution", "16",
               "--test-every", "3", "--background", "white", "--undistort", "never"])
    assert rc == 0
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["images"], cfg["resolution"], cfg["test_every"], cfg["background"], cfg["undistort"]) == (
        "images_2", 16, 3, "white", "never")
    assert main(["eval", str(run), "--no-lpips"]) == 0
    m = json.loads((run / "eval" / "metrics.json").read_text())
    assert m["num_views"] == 4 and m["image_size"] == [16, 12]  # 10 views, every 3rd; width 16 of 24x18
    gt = np.asarray(Image.open(run / "eval" / "gt" / "view_00.png"))
    assert gt.shape == (12, 16, 3)
    # The run's images_2 (not images/) are the ground truth: compare with its area-average.
    src = torch.from_numpy(np.asarray(Image.open(root / "images_2" / "view_00.png"), np.float32) / 255)
    ref = torch.nn.functional.interpolate(src.permute(2, 0, 1)[None], size=(12, 16), mode="area")[0].permute(1, 2, 0)
    np.testing.assert_allclose(gt / 255.0, ref.numpy(), atol=1 / 255 + 1e-6)
    # eval's own options override the saved ones
    assert main(["eval", str(run), "--no-lpips", "--no-save-images", "--test-every", "5", "--resolution", "1"]) == 0
    m = json.loads((run / "eval" / "metrics.json").read_text())
    assert m["num_views"] == 2 and m["image_size"] == [24, 18]
    # render of the run: the same test views at the saved size, over the saved background
    out = tmp_path / "frames"
    assert main(["render", str(run), str(out), "--cameras", "test"]) == 0
    files = sorted(out.iterdir())
    assert len(files) == 4 and Image.open(files[0]).size == (16, 12)
    assert main(["render", str(run), str(tmp_path / "f2"), "--cameras", "test", "--test-every", "0"]) != 0


@pytest.fixture
def tiny_scene_colmap(tmp_path):
    """10 views of 48x36 random images, images_2 at 24x18 (different content, to tell them apart)."""
    root = tmp_path / "scene"
    cams = _cams(10, 48, 36, f=40.0)
    names = [f"view_{k:02d}.png" for k in range(10)]
    _write_colmap(root, cams, names, model="PINHOLE", params_of=lambda c: [c.fx, c.fy, c.cx, c.cy])
    _write_images(root / "images_2", names, 24, 18)
    return root


def test_resolution_rules(tmp_path, capfd):
    from dpges.data.resolution import target_size

    assert target_size(1000, 750, 4) == (250, 188)
    assert target_size(1000, 750, -1) == (1000, 750)
    assert target_size(3200, 2400, -1) == (1600, 1200)
    assert target_size(600, 800, 300) == (300, 400)
    root = tmp_path / "big"
    cams = _cams(3, 1700, 20, f=900.0)
    _write_colmap(root, cams, NAMES[:3], model="PINHOLE", params_of=lambda c: [c.fx, c.fy, c.cx, c.cy])
    s = load_dataset(root, test_every=0)
    assert "3 image(s) of" in capfd.readouterr().err
    c = s.train[0].camera
    assert (c.width, c.height) == (1600, 19) and c.fx == pytest.approx(900 * 1600 / 1700)
    s = load_dataset(root, test_every=0, resolution=1)
    assert s.train[0].camera.width == 1700 and capfd.readouterr().err == ""
    with pytest.raises(DatasetError, match=r"--resolution 2000: .* is only 1700 px wide"):
        load_dataset(root, resolution=2000)
    with pytest.raises(DatasetError, match=r"--resolution 3: use 1, 2, 4 or 8"):
        load_dataset(root, resolution=3)


def test_bad_resolution_is_a_usage_error(tmp_path, capsys):
    from dpges.cli import main

    assert main(["train", str(tmp_path), str(tmp_path / "o"), "--resolution", "5"]) == 2
    assert "--resolution 5" in capsys.readouterr().err and not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------- broken input
def _break(root: Path, what: str) -> dict:
    cams = _cams(5)
    kw: dict = {}
    if what == "unknown_model":
        _write_colmap(root, cams, NAMES[:5], text=True)
        p = root / "sparse" / "0" / "cameras.txt"
        p.write_text(p.read_text().replace("SIMPLE_PINHOLE", "WEIRD_LENS"))
    elif what == "missing_images":
        _write_colmap(root, cams, NAMES[:5])
        (root / "images" / NAMES[2]).unlink()
    elif what == "no_registered":
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="SIMPLE_PINHOLE", width=W, height=H,
                                                        params=[30.0, W / 2, H / 2]))
        (root / "sparse" / "0").mkdir(parents=True)
        rec.write(str(root / "sparse" / "0"))
        _write_images(root / "images", NAMES[:2], W, H)
    elif what == "size_mismatch":
        _write_colmap(root, cams, NAMES[:5])
        _write_images(root / "images", NAMES[3:4], W, H + 7)
    elif what == "size_mismatch_distorted":
        rec = _colmap_model(cams, NAMES[:5], "SIMPLE_RADIAL", _srad, _points(), shared=True)
        (root / "sparse" / "0").mkdir(parents=True)
        rec.write(str(root / "sparse" / "0"))
        _write_images(root / "images", NAMES[:5], W, H)
        _write_images(root / "images", NAMES[1:2], 2 * W, 2 * H)
    elif what == "llff_count":
        _write_llff(root, cams, NAMES[:5])
        (root / "images" / NAMES[0]).unlink()
    elif what == "llff_aspect":
        _write_llff(root, cams, NAMES[:5], disk_size=(W, H + 9))
    elif what == "ns_missing":
        _write_nerfstudio(root, cams, NAMES[:5])
        (root / "images" / NAMES[4]).unlink()
    elif what == "ns_model":
        _write_nerfstudio(root, cams, NAMES[:5], extra={"camera_model": "EQUIRECTANGULAR"})
    elif what == "nothing":
        root.mkdir()
        (root / "notes.txt").write_text("x")
    return kw


@pytest.mark.parametrize("what, match", [
    ("unknown_model", r"cameras\.txt: unknown camera model WEIRD_LENS"),
    ("missing_images", r"1 of 5 images of the COLMAP model are missing in .*images: frame_002\.png"),
    ("no_registered", r"sparse/0 has no registered images"),
    ("size_mismatch", r"frame_003\.png is 40x37 but camera 4 of the COLMAP model is 40x30"),
    ("size_mismatch_distorted", r"frame_001\.png is 80x60 but .* of the same COLMAP camera 1 is 40x30"),
    ("llff_count", r"poses_bounds\.npy has 5 poses but .*images holds 4 image"),
    ("llff_aspect", r"frame_000\.png is 40x39 but row 0 of .*poses_bounds\.npy is for 40x30"),
    ("ns_missing", r"1 of 5 images named in .*transforms\.json are missing: images/frame_004\.png"),
    ("ns_model", r"transforms\.json frame .*camera_model 'EQUIRECTANGULAR' is not supported"),
    ("nothing", r"cannot tell the layout of .*looked for transforms_train\.json .*sparse/0/.*poses_bounds\.npy"
                r".*transforms\.json .*Found: notes\.txt"),
])
def test_broken_input_gives_one_clear_error(tmp_path, what, match):
    root = tmp_path / "s"
    kw = _break(root, what)
    with pytest.raises(DatasetError, match=match) as e:
        load_dataset(root, test_every=0, **kw)
    assert "\n" not in str(e.value)
