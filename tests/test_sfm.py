"""``dpges colmap``: SfM with pycolmap on rendered views with known cameras (~30-40 s in all).

Two scenes: boxes with smooth noise textures ray-cast here (many features, tight tolerances),
and views of the built-in ``dpges synth`` scene (fewer features: shiny and plain surfaces).
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dpges.data import Camera, load_dataset
from dpges.data.sfm import ColmapConfig, SfmError, choose_matcher, reconstruct, run_colmap


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |dst_i - (s R src_i + t)|^2 (Umeyama 1991)."""
    ms, md = src.mean(0), dst.mean(0)
    X, Y = src - ms, dst - md
    U, S, Vt = np.linalg.svd(Y.T @ X / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (X**2).sum(1).mean())
    return s, R, md - s * R @ ms


def _check_alignment(scene, truth, rms_max: float, max_max: float, rot_max_deg: float) -> None:
    """Camera centres agree with the truth up to a similarity, orientations after its rotation."""
    names = [v.camera.image_name for v in scene.train]
    est = np.stack([v.camera.center for v in scene.train])
    ref = np.stack([truth[n].center for n in names])
    s, R, t = umeyama(est, ref)
    resid = np.linalg.norm(s * est @ R.T + t - ref, axis=1)
    assert np.sqrt(np.mean(resid**2)) < rms_max and resid.max() < max_max, resid
    for v, n in zip(scene.train, names):
        dR = truth[n].R @ R @ v.camera.R.T  # identity when the orientations agree
        angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        assert angle < rot_max_deg, (n, angle)


# ---------------------------------------------------------------------------- own textured scene
def _bilinear(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    n = tex.shape[0]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    a, b = tex[v0 % n, u0 % n], tex[v0 % n, (u0 + 1) % n]
    c, d = tex[(v0 + 1) % n, u0 % n], tex[(v0 + 1) % n, (u0 + 1) % n]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


def _render_boxes(cam: Camera, boxes, textures) -> np.ndarray:
    """Ray-cast axis-aligned boxes with smooth random-noise textures (blobs SIFT finds)."""
    j, i = np.mgrid[0:cam.height, 0:cam.width]
    uv = np.stack([i + 0.5, j + 0.5], -1).reshape(-1, 2).astype(np.float64)
    d = cam.unproject(uv, np.ones(len(uv))) - cam.center
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = cam.center
    best = np.full(len(d), np.inf)
    col = np.ones((len(d), 3))
    for (lo, hi), tex in zip(boxes, textures):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
        tmin = np.minimum(t1, t2)
        tn, tf = tmin.max(1), np.maximum(t1, t2).min(1)
        hit = (tn <= tf) & (tn > 1e-6) & (tn < best)
        p = o + d[hit] * tn[hit, None]
        axis = tmin[hit].argmax(1)  # the face's normal axis; texture the other two
        rows = np.arange(len(p))
        s = p[rows, np.where(axis == 0, 1, 0)]
        t = p[rows, np.where(axis == 2, 1, 2)]
        c = 0.65 * _bilinear(tex, s * 5, t * 5) + 0.35 * _bilinear(tex[::-1], s * 17, t * 17)
        col[hit] = np.clip(c * np.array([0.75, 0.9, 1.0])[axis][:, None], 0, 1)
        best[hit] = tn[hit]
    return (col.reshape(cam.height, cam.width, 3) * 255 + 0.5).astype(np.uint8)


def _textured_photos(photos: Path, n: int = 10, W: int = 320, H: int = 240) -> dict:
    """n views on a 60-degree arc around boxes on a slab in front of a wall."""
    rng = np.random.default_rng(0)
    boxes = [((-3, -3, -0.2), (3, 3, 0.0)), ((-0.8, -0.6, 0.0), (0.0, 0.2, 0.8)),
             ((0.3, -0.2, 0.0), (0.9, 0.6, 0.5)), ((-0.3, 0.6, 0.0), (0.5, 1.0, 1.2)),
             ((-3, 2.0, 0.0), (3, 2.3, 2.0))]
    textures = [rng.random((48, 48, 3)) for _ in boxes]
    photos.mkdir()
    truth = {}
    for k in range(n):
        az = np.radians(-120 + 60 * k / (n - 1))
        cam = Camera.look_at([4 * np.cos(az), 4 * np.sin(az), 2.2], [0, 0.2, 0.4], [0, 0, 1],
                             0.9 * W, 0.9 * W, W / 2, H / 2, W, H)
        Image.fromarray(_render_boxes(cam, boxes, textures)).save(photos / f"v{k:02d}.png")
        truth[f"v{k:02d}.png"] = cam
    return truth


def test_sfm_recovers_cameras_of_textured_views(tmp_path):
    truth = _textured_photos(tmp_path / "photos")
    res = reconstruct(ColmapConfig(images_dir=tmp_path / "photos", out_dir=tmp_path / "scene", num_threads=2))
    assert (res.num_registered, res.num_images) == (10, 10) and res.unregistered == []
    assert res.num_points > 500 and res.mean_reprojection_error < 0.5
    import pycolmap

    with pycolmap.Database.open(str(tmp_path / "scene" / "distorted" / "database.db")) as db:
        assert db.num_cameras() == 1 and db.num_images() == 10  # single_camera=True
    scene = load_dataset(tmp_path / "scene", test_every=0)
    assert len(scene.train) == 10 and len(scene.points) == res.num_points
    # Cameras 4 units away: centres within 2 cm, orientations within half a degree.
    _check_alignment(scene, truth, rms_max=0.02, max_max=0.04, rot_max_deg=0.5)
    assert scene.train[0].camera.fx == pytest.approx(0.9 * 320, rel=0.01)


# ---------------------------------------------------------------------------- dpges synth scene
def _photos_of_synthetic_scene(base: Path, k: int = 10):
    """k overlapping views (nearest neighbours of a mid-elevation camera) rendered by dpges synth,
    copied as plain photos (composited on white); returns (photo dir, {name: ground-truth Camera})."""
    from dpges.data.synth import SynthConfig, generate_scene

    generate_scene(SynthConfig(out_dir=base / "synth", width=480, height=360, num_train=32, num_test=1,
                               seed=0, background="white", samples=2))
    gt = load_dataset(base / "synth", num_random_points=10)
    C = np.stack([v.camera.center for v in gt.train])
    elev = np.degrees(np.arcsin(C[:, 2] / np.linalg.norm(C, axis=1)))
    ref = int(np.argmin(np.abs(elev - 35)))
    dist = np.linalg.norm(C - C[ref], axis=1)
    dist[(elev < 18) | (elev > 62)] = np.inf  # grazing and top-down views see little texture
    photos = base / "photos"
    photos.mkdir()
    truth = {}
    for i in np.argsort(dist)[:k]:
        name = f"view_{i:03d}.png"
        shutil.copy(gt.train[i].image_path, photos / name)
        truth[name] = gt.train[i].camera
    return photos, truth


def test_dpges_colmap_on_synthetic_scene_views(tmp_path, capsys):
    photos, truth = _photos_of_synthetic_scene(tmp_path)
    out = tmp_path / "scene"
    rc = run_colmap(ColmapConfig(images_dir=photos, out_dir=out, num_threads=2))
    printed = capsys.readouterr().out
    assert rc == 0, printed
    m = re.search(r"registered (\d+)/(\d+) images, (\d+) points, mean reprojection error ([\d.]+) px", printed)
    assert m, printed
    registered, total, points, reproj = int(m[1]), int(m[2]), int(m[3]), float(m[4])
    assert total == 10 and registered >= 8
    assert points >= 100 and reproj < 1.0
    # which photos were dropped: printed, and listed in dropped.txt
    dropped = (out / "dropped.txt").read_text().split()
    assert len(dropped) == total - registered
    assert ("dropped: none" in printed) == (registered == total)
    assert all(n in printed for n in dropped)

    # The result is a COLMAP scene that the reader loads (PINHOLE after undistortion).
    scene = load_dataset(out, test_every=0)
    assert scene.kind == "colmap" and len(scene.train) == registered and len(scene.points) == points
    assert not (out / "undistorted").exists()  # already PINHOLE: no further step
    # The cameras are 4 units from the scene centre.
    _check_alignment(scene, truth, rms_max=0.08, max_max=0.2, rot_max_deg=2.0)
    names = [v.camera.image_name for v in scene.train]
    # Focal length within 5 % of the truth (estimated with a SIMPLE_RADIAL model).
    cam = scene.train[0].camera
    assert cam.fx == pytest.approx(truth[names[0]].fx, rel=0.05)
    assert abs(cam.width - 480) <= 8 and abs(cam.height - 360) <= 8
    img = scene.image(scene.train[0])
    assert img.shape == (cam.height, cam.width, 3) and 0.2 < float(img.mean()) < 1.0


def test_sfm_bad_input(tmp_path, capsys):
    with pytest.raises(SfmError, match="does not exist"):
        reconstruct(ColmapConfig(images_dir=tmp_path / "nope", out_dir=tmp_path / "o"))
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(photos / "a.png")
    with pytest.raises(SfmError, match="needs at least 2 overlapping photos"):
        reconstruct(ColmapConfig(images_dir=photos, out_dir=tmp_path / "o"))
    with pytest.raises(SfmError, match="must not be inside IMAGES_DIR"):
        reconstruct(ColmapConfig(images_dir=photos, out_dir=photos / "out"))
    (tmp_path / "o" / "sparse").mkdir(parents=True)
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(photos / "b.png")
    assert run_colmap(ColmapConfig(images_dir=photos, out_dir=tmp_path / "o")) == 2
    assert "--overwrite" in capsys.readouterr().err
    Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(photos / "c.png")
    with pytest.raises(SfmError, match=r"different sizes \(32x24: 1 \(e\.g\. c\.png\); 32x32: 2.*--no-single-camera"):
        reconstruct(ColmapConfig(images_dir=photos, out_dir=tmp_path / "o2"))
    with pytest.raises(SfmError, match="num_threads"):
        reconstruct(ColmapConfig(images_dir=photos, out_dir=tmp_path / "o2", num_threads=0))


def test_matcher_choice():
    assert choose_matcher("auto", 50) == "exhaustive"
    assert choose_matcher("auto", 51) == "sequential"
    assert choose_matcher("exhaustive", 300) == "exhaustive"
    assert choose_matcher("sequential", 5) == "sequential"


def test_sfm_textureless_photos_fail_clearly(tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(3):
        Image.fromarray(np.full((64, 80, 3), 40 * k + 60, np.uint8)).save(photos / f"flat_{k}.png")
    rc = run_colmap(ColmapConfig(images_dir=photos, out_dir=tmp_path / "o", num_threads=1))
    assert rc == 2
    assert "no reconstruction" in capsys.readouterr().err
