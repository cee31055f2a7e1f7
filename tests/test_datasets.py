"""Dataset readers on tiny scenes written by the tests themselves."""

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
from dpges.data.images import ImageCache

ANGLE = 0.8


# ---------------------------------------------------------------------------- NeRF-Synthetic
def _nerf_cams(n: int, W: int, H: int) -> list[Camera]:
    fx = 0.5 * W / math.tan(0.5 * ANGLE)
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n
        eye = [4 * math.cos(a), 4 * math.sin(a), 1.5 + 0.1 * k]
        cams.append(Camera.look_at(eye, [0, 0, 0], [0, 0, 1], fx, fx, W / 2, H / 2, W, H))
    return cams


def _rgba(W: int, H: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, size=(H, W, 4), dtype=np.uint8)
    img[0, 0, 3] = 0  # a fully transparent pixel
    img[0, 1, 3] = 255  # a fully opaque one
    return img


def write_nerf_scene(root: Path, W: int = 16, H: int = 12, n_train: int = 3, n_test: int = 2,
                     json_W: int | None = None) -> dict:
    """A NeRF-Synthetic folder; returns {split: [(Camera at json_W size, rgba uint8)]}."""
    root.mkdir(parents=True, exist_ok=True)
    out = {}
    for split, n in (("train", n_train), ("test", n_test)):
        (root / split).mkdir(exist_ok=True)
        frames, items = [], []
        for k, cam in enumerate(_nerf_cams(n, W, H)):
            rgba = _rgba(W, H, seed=hash((split, k)) % 1000)
            Image.fromarray(rgba, "RGBA").save(root / split / f"r_{k}.png")
            frames.append({"file_path": f"./{split}/r_{k}", "rotation": 0.0,
                           "transform_matrix": cam.to_nerf_synthetic().tolist()})
            items.append((cam, rgba))
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": ANGLE, "frames": frames}))
        out[split] = items
    return out


def _composite(rgba: np.ndarray, bg) -> np.ndarray:
    f = rgba.astype(np.float64) / 255
    return f[..., :3] * f[..., 3:] + np.asarray(bg) * (1 - f[..., 3:])


def test_nerf_synthetic_reads_cameras_images_and_white_background(tmp_path):
    truth = write_nerf_scene(tmp_path / "s")
    scene = load_dataset(tmp_path / "s", num_random_points=500, seed=3)
    assert scene.kind == "nerf_synthetic" and scene.bounded
    assert (len(scene.train), len(scene.test)) == (3, 2)
    assert scene.background == (1.0, 1.0, 1.0)
    fx = 0.5 * 16 / math.tan(0.5 * ANGLE)
    for view, (cam, rgba) in zip(scene.train + scene.test, truth["train"] + truth["test"]):
        c = view.camera
        assert (c.width, c.height, c.cx, c.cy) == (16, 12, 8.0, 6.0)
        assert c.fx == pytest.approx(fx, rel=1e-12) and c.fy == pytest.approx(fx, rel=1e-12)
        np.testing.assert_allclose(c.R, cam.R, atol=1e-9)
        np.testing.assert_allclose(c.t, cam.t, atol=1e-9)
        assert c.background == (1.0, 1.0, 1.0)
        img = scene.image(view)
        assert img.shape == (12, 16, 3) and img.dtype == torch.float32
        np.testing.assert_allclose(img.numpy(), _composite(rgba, (1, 1, 1)), atol=1e-6)
        assert img[0, 0].tolist() == [1.0, 1.0, 1.0]  # transparent pixel shows the background
        np.testing.assert_allclose(scene.alpha(view).numpy(), rgba[..., 3] / 255, atol=1e-7)
    assert scene.train[1].camera.image_name == "train/r_1"
    # Random initial cloud as 3DGS: in the [-1.3, 1.3] cube, nearly grey, reproducible by seed.
    assert scene.points.shape == (500, 3) and scene.points.dtype == np.float32
    assert np.abs(scene.points).max() <= 1.3 and np.abs(scene.points).max() > 1.2
    assert np.all((scene.colors >= 0.5) & (scene.colors < 0.5 + 0.2821 / 255))
    again = load_dataset(tmp_path / "s", num_random_points=500, seed=3)
    np.testing.assert_array_equal(again.points, scene.points)
    # Extent (3DGS getNerfppNorm) from the train camera centres.
    C = np.stack([v.camera.center for v in scene.train])
    assert scene.scene_extent == pytest.approx(1.1 * np.linalg.norm(C - C.mean(0), axis=1).max())


def test_nerf_synthetic_black_background_and_downscale(tmp_path):
    truth = write_nerf_scene(tmp_path / "s", W=16, H=12)
    scene = load_dataset(tmp_path / "s", background="black", downscale=2, num_random_points=10)
    view = scene.test[1]
    cam, rgba = truth["test"][1]
    c = view.camera
    assert (c.width, c.height) == (8, 6)
    assert c.fx == pytest.approx(0.5 * 8 / math.tan(0.5 * ANGLE)) and (c.cx, c.cy) == (4.0, 3.0)
    # Expected: 2x2 box average of premultiplied colour, then composite on black.
    f = rgba.astype(np.float64) / 255
    pm = np.concatenate([f[..., :3] * f[..., 3:], f[..., 3:]], -1)
    box = pm.reshape(6, 2, 8, 2, 4).mean(axis=(1, 3))
    np.testing.assert_allclose(scene.image(view).numpy(), box[..., :3], atol=1e-6)
    np.testing.assert_allclose(scene.alpha(view).numpy(), box[..., 3], atol=1e-6)
    white = load_dataset(tmp_path / "s", background="white", downscale=2, num_random_points=10)
    np.testing.assert_allclose(white.image(white.test[1]).numpy(), box[..., :3] + (1 - box[..., 3:]), atol=1e-6)
    gray = load_dataset(tmp_path / "s", background=(0.25, 0.5, 0.75), num_random_points=10)
    np.testing.assert_allclose(gray.image(gray.test[1]).numpy(), _composite(rgba, (0.25, 0.5, 0.75)), atol=1e-6)


def test_nerf_synthetic_focal_scales_with_actual_width(tmp_path):
    # JSONs made for 16x12 but PNGs resized to 32x24 (as a downscaled copy of the dataset would be).
    write_nerf_scene(tmp_path / "s", W=16, H=12)
    for p in (tmp_path / "s").glob("*/*.png"):
        Image.open(p).resize((32, 24)).save(p)
    scene = load_dataset(tmp_path / "s", num_random_points=10)
    c = scene.train[0].camera
    assert (c.width, c.height) == (32, 24)
    assert c.fx == pytest.approx(0.5 * 32 / math.tan(0.5 * ANGLE))
    assert c.fov_x == pytest.approx(ANGLE)


def test_nerf_synthetic_points_ply_and_depth_maps(tmp_path):
    from plyfile import PlyData, PlyElement

    write_nerf_scene(tmp_path / "s")
    v = np.array([(0.1, 0.2, 0.3, 255, 0, 128), (-1.0, 2.0, 0.5, 0, 10, 20)],
                 dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "s" / "points3d.ply"))
    depth = np.arange(12 * 16, dtype=np.float32).reshape(12, 16)
    np.save(tmp_path / "s" / "train" / "r_0_depth.npy", depth)
    scene = load_dataset(tmp_path / "s")
    np.testing.assert_allclose(scene.points, [[0.1, 0.2, 0.3], [-1.0, 2.0, 0.5]], atol=1e-7)
    np.testing.assert_allclose(scene.colors, [[1.0, 0.0, 128 / 255], [0.0, 10 / 255, 20 / 255]], atol=1e-7)
    assert scene.train[0].depth_path is not None and scene.train[1].depth_path is None
    np.testing.assert_array_equal(scene.depth(scene.train[0]).numpy(), depth)
    assert scene.depth(scene.train[1]) is None
    # Downscaled maps: depth averaged over valid (> 0) pixels only, normals renormalised.
    depth[:, :8] = 0.0
    normal = np.zeros((12, 16, 3), np.float32)
    normal[..., 2] = 1.0
    normal[0, 0] = [1.0, 0.0, 0.0]
    np.save(tmp_path / "s" / "train" / "r_0_depth.npy", depth)
    np.save(tmp_path / "s" / "train" / "r_0_normal.npy", normal)
    half = load_dataset(tmp_path / "s", downscale=2)
    d2 = half.depth(half.train[0]).numpy()
    assert d2.shape == (6, 8) and np.all(d2[:, :4] == 0)
    np.testing.assert_allclose(d2[:, 4:], depth.reshape(6, 2, 8, 2)[:, :, 4:].mean((1, 3)), rtol=1e-6)
    n2 = half.normal(half.train[0]).numpy()
    np.testing.assert_allclose(n2[0, 0], np.array([1, 0, 3]) / np.sqrt(10), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(n2, axis=-1), 1.0, atol=1e-6)


def test_nerf_synthetic_instant_ngp_intrinsics_scale_with_image_size(tmp_path):
    write_nerf_scene(tmp_path / "s", W=16, H=12)
    for split in ("train", "test"):
        p = tmp_path / "s" / f"transforms_{split}.json"
        meta = json.loads(p.read_text())
        meta.update({"fl_x": 20.0, "fl_y": 21.0, "cx": 7.5, "cy": 6.5, "w": 8, "h": 6})
        p.write_text(json.dumps(meta))
    c = load_dataset(tmp_path / "s", num_random_points=10).train[0].camera
    # The JSON describes 8x6 images; the files are 16x12, so every intrinsic doubles.
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (40.0, 42.0, 15.0, 13.0, 16, 12)


@pytest.mark.parametrize(
    "breakage, match",
    [
        ("missing_test_json", r"missing transforms_test\.json"),
        ("missing_image", r"missing on disk: \./train/r_1"),
        ("mismatched_sizes", r"mismatched sizes \(16x12: 4 file\(s\).*; 8x8: 1 file"),
        ("empty_split", r"test split is empty"),
        ("corrupt_json", r"transforms_train\.json is not valid JSON \(line 1"),
        ("bad_matrix", r"frame 1: 'transform_matrix' must be a finite 4x4"),
        ("corrupt_png", r"cannot read image .*r_0\.png"),
        ("no_angle", r"missing 'camera_angle_x'"),
        ("scaled_pose", r"not a proper rotation"),
    ],
)
def test_nerf_synthetic_bad_input(tmp_path, breakage, match):
    root = tmp_path / "s"
    write_nerf_scene(root)
    tj = root / "transforms_train.json"
    meta = json.loads(tj.read_text())
    if breakage == "missing_test_json":
        (root / "transforms_test.json").unlink()
    elif breakage == "missing_image":
        (root / "train" / "r_1.png").unlink()
    elif breakage == "mismatched_sizes":
        Image.fromarray(np.zeros((8, 8, 4), np.uint8)).save(root / "test" / "r_1.png")
    elif breakage == "empty_split":
        (root / "transforms_test.json").write_text(json.dumps({"camera_angle_x": ANGLE, "frames": []}))
    elif breakage == "corrupt_json":
        tj.write_text(tj.read_text()[:40])
    elif breakage == "bad_matrix":
        meta["frames"][1]["transform_matrix"] = [[1, 0, 0], [0, 1, 0]]
        tj.write_text(json.dumps(meta))
    elif breakage == "corrupt_png":
        (root / "train" / "r_0.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    elif breakage == "no_angle":
        del meta["camera_angle_x"]
        tj.write_text(json.dumps(meta))
    elif breakage == "scaled_pose":
        meta["frames"][0]["transform_matrix"] = (np.array(meta["frames"][0]["transform_matrix"]) * 2).tolist()
        tj.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=match):
        load_dataset(root, num_random_points=10)


def test_layout_detection_errors(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="cannot tell the layout.*an empty folder"):
        load_dataset(tmp_path / "empty")
    (tmp_path / "photos" / "images").mkdir(parents=True)
    with pytest.raises(DatasetError, match="run `dpges colmap"):
        load_dataset(tmp_path / "photos")
    write_nerf_scene(tmp_path / "s")
    with pytest.raises(DatasetError, match="downscale must be an integer"):
        load_dataset(tmp_path / "s", downscale=0)
    with pytest.raises(DatasetError, match="unknown background"):
        load_dataset(tmp_path / "s", background="purple")


# ---------------------------------------------------------------------------- image cache
def test_image_cache_is_lru_within_byte_budget():
    cache = ImageCache(max_bytes=1000)
    loads = []

    def loader(k):
        def f():
            loads.append(k)
            return np.zeros(400, np.uint8)
        return f

    for k in "abc":
        cache.get(k, loader(k))
    assert len(cache) == 2 and cache.nbytes == 800  # "a" evicted
    cache.get("b", loader("b"))  # hit: "b" becomes most recent
    cache.get("d", loader("d"))  # evicts "c", the least recently used
    cache.get("c", loader("c"))
    assert loads == ["a", "b", "c", "d", "c"]
    assert cache.hits == 1 and cache.nbytes <= 1000
    big = cache.get("big", lambda: np.zeros(5000, np.uint8))
    assert big.size == 5000 and "big" not in cache._items


def test_scene_image_cache_respects_budget(tmp_path):
    write_nerf_scene(tmp_path / "s", W=64, H=64, n_train=10, n_test=2)
    one = 64 * 64 * 4  # a full-resolution image is cached as uint8 RGBA
    scene = load_dataset(tmp_path / "s", num_random_points=10, image_cache_mb=3.5 * one / 2**20)
    first = [scene.image(v) for v in scene.train]
    assert len(scene.cache) == 3 and scene.cache.nbytes == 3 * one
    # Evicted images decode again to the same pixels.
    torch.testing.assert_close(scene.image(scene.train[0]), first[0], rtol=0, atol=0)
    nocache = load_dataset(tmp_path / "s", num_random_points=10, image_cache_mb=0)
    torch.testing.assert_close(nocache.image(nocache.train[4]), first[4], rtol=0, atol=0)
    assert len(nocache.cache) == 0


def test_composited_image_cache_returns_fresh_copies_per_background(tmp_path):
    items = write_nerf_scene(tmp_path / "s", W=16, H=12, n_train=3, n_test=1)
    scene = load_dataset(tmp_path / "s", num_random_points=10)
    view, rgba = scene.train[1], items["train"][1][1]
    a = scene.image(view)
    first = a.clone()
    np.testing.assert_allclose(a.numpy(), _composite(rgba, (1.0, 1.0, 1.0)), atol=1e-6)
    a.fill_(0.5)  # a caller writing into its image must not change the next one
    b = scene.image(view)
    assert torch.equal(b, first) and b.data_ptr() != scene.image(view).data_ptr()
    scene.background = (0.0, 0.0, 0.0)  # another background is another composite, not the cached one
    np.testing.assert_allclose(scene.image(view).numpy(), _composite(rgba, (0.0, 0.0, 0.0)), atol=1e-6)


# ---------------------------------------------------------------------------- COLMAP
COLMAP_NAMES = [f"img_{k:02d}.png" for k in (7, 3, 11, 0, 5, 9, 1, 10, 2, 8, 4, 6)]  # unsorted on purpose


def _colmap_truth(n: int, W: int, H: int):
    cams = []
    for k in range(n):
        a = 0.15 * k
        cams.append(Camera.look_at([5 * math.sin(a), -5 * math.cos(a), 1.0], [0, 0, 0.3], [0, 0, 1],
                                   30.0, 31.0, W / 2 + 0.3, H / 2 - 0.2, W, H))
    return cams


def write_colmap_scene(root: Path, *, model: str = "PINHOLE", params=None, W: int = 32, H: int = 24,
                       n: int = 12, text: bool = False, image_size=None, image_dir: str = "images",
                       names=None, n_points: int = 20):
    """A COLMAP scene built with pycolmap's Reconstruction API. Returns (cams by name, xyz, rgb)."""
    names = names or COLMAP_NAMES[:n]
    cams = _colmap_truth(n, W, H)
    rec = pycolmap.Reconstruction()
    if params is None:
        params = {"PINHOLE": [30.0, 31.0, W / 2 + 0.3, H / 2 - 0.2],
                  "SIMPLE_PINHOLE": [30.0, W / 2 + 0.3, H / 2 - 0.2]}[model]
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model=model, width=W, height=H, params=params))
    pc_cam = rec.cameras[1]
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.5, 0.5, size=(n_points, 3))
    rgb = rng.integers(0, 256, size=(n_points, 3), dtype=np.uint8)
    by_name = {}
    for i, (name, cam) in enumerate(zip(names, cams)):
        q, t = cam.to_colmap()
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), t)
        # Keypoints = pycolmap's own projection of the points (an independent oracle).
        xc = xyz @ pose.rotation.matrix().T + pose.translation
        kps = pc_cam.img_from_cam(xc)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1, keypoints=kps), pose)
        by_name[name] = (cam, kps)
    for j in range(n_points):
        tr = pycolmap.Track()
        for i in range(n):
            tr.add_element(i + 1, j)
        rec.add_point3D(xyz[j], tr, rgb[j])
    model_dir = root / "sparse" / "0"
    model_dir.mkdir(parents=True)
    (rec.write_text if text else rec.write)(str(model_dir))
    (root / image_dir).mkdir(parents=True, exist_ok=True)
    iw, ih = image_size or (W, H)
    for k, name in enumerate(names):
        img = np.random.default_rng(k).integers(0, 256, size=(ih, iw, 3), dtype=np.uint8)
        (root / image_dir / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(root / image_dir / name, format="PNG")
    return by_name, xyz.astype(np.float32), rgb.astype(np.float32) / 255


@pytest.mark.parametrize("text", [False, True])
def test_colmap_reader_binary_and_text(tmp_path, text):
    truth, xyz, rgb = write_colmap_scene(tmp_path / "c", text=text)
    scene = load_dataset(tmp_path / "c")
    assert scene.kind == "colmap" and not scene.bounded and scene.background == (0.0, 0.0, 0.0)
    ordered = sorted(truth)
    # Every 8th image (after sorting by name) is a test view.
    assert [v.camera.image_name for v in scene.test] == [ordered[0], ordered[8]]
    assert [v.camera.image_name for v in scene.train] == [n for k, n in enumerate(ordered) if k % 8]
    assert [v.index for v in scene.train] == list(range(10))
    for v in scene.train + scene.test:
        cam, kps = truth[v.camera.image_name]
        c = v.camera
        np.testing.assert_allclose(c.R, cam.R, atol=1e-9)
        np.testing.assert_allclose(c.t, cam.t, atol=1e-9)
        assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == pytest.approx((30, 31, 16.3, 11.8, 32, 24))
        # Our projection of the model's points lands on the keypoints pycolmap computed.
        uv, _ = c.project(scene.points.astype(np.float64))
        np.testing.assert_allclose(uv, kps, atol=1e-4)
        img = scene.image(v)
        assert img.shape == (24, 32, 3) and scene.alpha(v) is None
        ref = np.asarray(Image.open(v.image_path), dtype=np.float32) / 255
        np.testing.assert_allclose(img.numpy(), ref, atol=1e-7)
    np.testing.assert_allclose(scene.points, xyz, atol=1e-6)
    np.testing.assert_allclose(scene.colors, rgb, atol=1e-7)
    assert scene.points.dtype == np.float32 and scene.colors.dtype == np.float32


def test_colmap_simple_pinhole_white_background_and_no_test_split(tmp_path):
    write_colmap_scene(tmp_path / "c", model="SIMPLE_PINHOLE", n=5)
    scene = load_dataset(tmp_path / "c", background="white", test_every=0)
    assert len(scene.train) == 5 and scene.test == []
    c = scene.train[0].camera
    assert (c.fx, c.fy) == (30.0, 30.0) and c.background == (1.0, 1.0, 1.0)


def test_colmap_images_n_folder_scales_intrinsics(tmp_path):
    truth, _, _ = write_colmap_scene(tmp_path / "c", W=32, H=24)
    (tmp_path / "c" / "images_4").mkdir()
    for p in (tmp_path / "c" / "images").iterdir():
        Image.open(p).resize((8, 6)).save(tmp_path / "c" / "images_4" / p.name)
    for scene in (load_dataset(tmp_path / "c", downscale=4), load_dataset(tmp_path / "c", images="images_4")):
        c = scene.train[0].camera
        assert scene.train[0].image_path.parent.name == "images_4"
        assert (c.width, c.height) == (8, 6)
        assert (c.fx, c.fy, c.cx, c.cy) == pytest.approx((7.5, 7.75, 16.3 / 4, 11.8 / 4))
        assert scene.image(scene.train[0]).shape == (6, 8, 3)
    # downscale=2 has no images_2: resampled in memory, intrinsics halved.
    s2 = load_dataset(tmp_path / "c", downscale=2)
    c = s2.train[0].camera
    assert s2.train[0].image_path.parent.name == "images"
    assert (c.width, c.height, c.fx, c.cx) == pytest.approx((16, 12, 15.0, 8.15))
    full = np.asarray(Image.open(s2.train[0].image_path), dtype=np.float64) / 255
    np.testing.assert_allclose(s2.image(s2.train[0]).numpy(), full.reshape(12, 2, 16, 2, 3).mean((1, 3)), atol=1e-6)


def test_colmap_robust_name_matching(tmp_path):
    names = [f"sub/IMG_{k}.JPG" for k in range(3)]
    write_colmap_scene(tmp_path / "c", n=3, names=names)
    # On disk: lower-case extension in one, re-encoded as PNG in another.
    d = tmp_path / "c" / "images" / "sub"
    (d / "IMG_0.JPG").rename(d / "IMG_0.jpg")
    Image.open(d / "IMG_1.JPG").save(d / "IMG_1.png")
    (d / "IMG_1.JPG").unlink()
    scene = load_dataset(tmp_path / "c", test_every=0)
    assert [v.image_path.name for v in scene.train] == ["IMG_0.jpg", "IMG_1.png", "IMG_2.JPG"]


def test_colmap_distorted_model_needs_undistortion(tmp_path):
    write_colmap_scene(tmp_path / "c", model="SIMPLE_RADIAL", params=[30.0, 16.0, 12.0, 0.05], n=9)
    with pytest.raises(DatasetError, match=r"SIMPLE_RADIAL with lens distortion.*--undistort never.*--undistort auto"):
        load_dataset(tmp_path / "c", undistort="never")
    scene = load_dataset(tmp_path / "c", undistort_dir=tmp_path / "und")
    assert scene.root == tmp_path / "und" and (tmp_path / "und" / "sparse" / "0").is_dir()
    c = scene.train[0].camera
    assert scene.train[0].image_path.parent == tmp_path / "und" / "images"
    assert scene.image(scene.train[0]).shape == (c.height, c.width, 3)
    assert len(scene.train) + len(scene.test) == 9 and len(scene.points) == 20
    # A zero-distortion SIMPLE_RADIAL camera is a pinhole camera: loaded directly.
    write_colmap_scene(tmp_path / "z", model="SIMPLE_RADIAL", params=[30.0, 16.0, 12.0, 0.0], n=3)
    assert load_dataset(tmp_path / "z").train[0].camera.fx == 30.0


@pytest.mark.parametrize(
    "breakage, match",
    [
        ("missing_image", r"1 of 12 images of the COLMAP model are missing in .*images: img_05\.png"),
        ("aspect", r"is 32x20 but camera 1 of the COLMAP model is 32x24"),
        ("corrupt_model", r"cannot read the COLMAP model in .*sparse/0"),
        ("no_model", r"no COLMAP model in .*sparse"),
        ("no_images_dir", r"has no images/ folder; found images_8"),
        ("empty_train", r"train split is empty"),
        ("bad_images_arg", r"image folder .*images_3 does not exist"),
    ],
)
def test_colmap_bad_input(tmp_path, breakage, match):
    root = tmp_path / "c"
    write_colmap_scene(root, n=1 if breakage == "empty_train" else 12)
    kw = {}
    if breakage == "missing_image":
        (root / "images" / "img_05.png").unlink()
    elif breakage == "aspect":
        Image.fromarray(np.zeros((20, 32, 3), np.uint8)).save(root / "images" / "img_03.png")
    elif breakage == "corrupt_model":
        p = root / "sparse" / "0" / "images.bin"
        p.write_bytes(p.read_bytes()[:50])
    elif breakage == "no_model":
        shutil.rmtree(root / "sparse" / "0")
    elif breakage == "no_images_dir":
        (root / "images").rename(root / "images_8")
    elif breakage == "bad_images_arg":
        kw["images"] = "images_3"
    with pytest.raises(DatasetError, match=match):
        load_dataset(root, **kw)


def test_zero_random_points_gives_empty_cloud():
    from dpges.data.dataset import DatasetError
    from dpges.data.nerf_synthetic import random_points

    xyz, rgb = random_points(0, seed=0)
    assert xyz.shape == (0, 3) and rgb.shape == (0, 3)
    with pytest.raises(DatasetError, match=">= 0"):
        random_points(-1, seed=0)
