"""Tests of ``dpges synth`` (the built-in scene): layout, camera convention, depth/normal maps,
determinism, novelty of test views, image content, the initial cloud, folder safety.

Every test renders with real OpenGL (headless EGL). Without EGL they fail with the generator's
message; they are never skipped.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from plyfile import PlyData

from dpges.data.camera import Camera
from dpges.data.synth import SynthConfig, SynthError, generate_scene, plan_scene, run_synth
from dpges.data.synth.geometry import GROUND_Z

W = H = 32
SMALL = dict(width=W, height=H, num_train=6, num_test=2, depth_normals=True, num_points=4000, seed=3)


def _egl_or_fail():
    from dpges.data.synth.render import create_context

    try:
        create_context().release()
    except SynthError as e:
        pytest.fail(f"headless OpenGL is required for dpges synth tests and is unavailable: {e}")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    _egl_or_fail()
    out = tmp_path_factory.mktemp("synth") / "scene"
    generate_scene(SynthConfig(out, **SMALL))
    return out


@pytest.fixture(scope="module")
def planned(scene_dir):
    return plan_scene(SynthConfig(scene_dir, **SMALL))


# ------------------------------------------------------------------ an independent reader
def _read_split(root: Path, split: str):
    """Minimal NeRF-Synthetic reader written from the format's definition (not dpges code):
    fx = W / (2 tan(angle_x / 2)), principal point at the centre, OpenGL c2w -> OpenCV by
    flipping the camera's y and z axes."""
    meta = json.loads((root / f"transforms_{split}.json").read_text())
    views = []
    for fr in meta["frames"]:
        c2w = np.array(fr["transform_matrix"], dtype=np.float64)
        rgba = np.asarray(Image.open(root / (fr["file_path"] + ".png"))).astype(np.float64) / 255.0
        h, w = rgba.shape[:2]
        f = 0.5 * w / math.tan(0.5 * meta["camera_angle_x"])
        w2c = np.linalg.inv(c2w @ np.diag([1.0, -1.0, -1.0, 1.0]))
        views.append(dict(file=fr["file_path"], c2w=c2w, w2c=w2c, f=f, w=w, h=h, rgba=rgba,
                          depth_path=root / (fr["file_path"] + "_depth.npy"),
                          normal_path=root / (fr["file_path"] + "_normal.npy")))
    return meta, views


def _project(view, X):
    """(N,3) world -> integer pixel (i, j), continuous (u, v), view z, in-image mask."""
    x = X @ view["w2c"][:3, :3].T + view["w2c"][:3, 3]
    u = view["f"] * x[:, 0] / x[:, 2] + 0.5 * view["w"]
    v = view["f"] * x[:, 1] / x[:, 2] + 0.5 * view["h"]
    i, j = np.floor(u).astype(int), np.floor(v).astype(int)
    inside = (x[:, 2] > 0) & (i >= 0) & (i < view["w"]) & (j >= 0) & (j < view["h"])
    return i.clip(0, view["w"] - 1), j.clip(0, view["h"] - 1), u, v, x[:, 2], inside


def _mesh_ids(planned, *names):
    all_names = [m.name for m in planned.layout.meshes]
    return np.isin(planned.mesh_index, [all_names.index(n) for n in names])


# ------------------------------------------------------------------ layout
def test_layout(scene_dir):
    for name in ("transforms_train.json", "transforms_val.json", "transforms_test.json", "points3d.ply", "scene.json"):
        assert (scene_dir / name).is_file(), name
    scene = json.loads((scene_dir / "scene.json").read_text())
    assert scene["generator"] == "dpges synth" and scene["complete"] is True
    assert scene["config"]["seed"] == SMALL["seed"]
    lo, hi = np.array(scene["bounds"])
    assert np.all(lo > -1.3) and np.all(hi < 1.3)  # inside the 3DGS random-init cube
    for split, n, folder in (("train", 6, "train"), ("test", 2, "test"), ("val", 2, "test")):
        meta = json.loads((scene_dir / f"transforms_{split}.json").read_text())
        assert meta["camera_angle_x"] == pytest.approx(0.6911112070083618)
        assert [fr["file_path"] for fr in meta["frames"]] == [f"./{folder}/r_{i}" for i in range(n)]
        for fr in meta["frames"]:
            M = np.array(fr["transform_matrix"])
            assert M.shape == (4, 4)
            np.testing.assert_allclose(M[3], [0, 0, 0, 1])
            np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-9)
            assert np.linalg.det(M[:3, :3]) == pytest.approx(1.0)
            assert np.linalg.norm(M[:3, 3]) == pytest.approx(4.0)
            assert M[2, 3] > 0  # upper hemisphere (+z up)
            # Blender camera looks along its -z: towards the origin
            np.testing.assert_allclose(-M[:3, 2], -M[:3, 3] / np.linalg.norm(M[:3, 3]), atol=1e-9)
            im = Image.open(scene_dir / (fr["file_path"] + ".png"))
            assert im.mode == "RGBA" and im.size == (W, H)
            d = np.load(scene_dir / (fr["file_path"] + "_depth.npy"))
            n_ = np.load(scene_dir / (fr["file_path"] + "_normal.npy"))
            assert d.dtype == np.float32 and d.shape == (H, W)
            assert n_.dtype == np.float32 and n_.shape == (H, W, 3)
            hit = d > 0
            assert 0.05 < hit.mean() < 0.95  # the object covers part of the frame, not all of it
            np.testing.assert_allclose(np.linalg.norm(n_[hit], axis=-1), 1.0, atol=1e-5)
            assert np.all(n_[~hit] == 0)
            alpha = np.asarray(im)[..., 3]
            assert np.all(alpha[hit] > 0)  # a pixel whose centre ray hits something is covered
            assert alpha.min() == 0 and alpha.max() == 255
            assert 0 < ((alpha > 0) & (alpha < 255)).sum()  # antialiased edges


# ------------------------------------------------------------------ camera convention
def test_surface_points_project_into_alpha(scene_dir, planned):
    P = planned.points_clean
    for split in ("train", "test"):
        _, views = _read_split(scene_dir, split)
        for v in views:
            i, j, _, _, _, inside = _project(v, P)
            assert inside.mean() > 0.995, v["file"]
            on_alpha = inside & (v["rgba"][j, i, 3] > 0)
            assert on_alpha.mean() > 0.99, (v["file"], on_alpha.mean())
            # Power check: a reader that forgets the OpenGL->OpenCV axis flip would not match.
            wrong = dict(v, w2c=np.linalg.inv(v["c2w"]))
            i2, j2, _, _, _, in2 = _project(wrong, P)
            assert (in2 & (v["rgba"][j2, i2, 3] > 0)).mean() < 0.5


def test_camera_class_agrees_with_reader(scene_dir, planned):
    meta, views = _read_split(scene_dir, "train")
    for v, cam in zip(views, planned.train):
        c = Camera.from_nerf_synthetic(v["c2w"], meta["camera_angle_x"], W, H)
        np.testing.assert_allclose(c.world_to_camera(), v["w2c"], atol=1e-9)
        np.testing.assert_allclose(c.world_to_camera(), cam.world_to_camera(), atol=1e-9)
        assert c.fx == pytest.approx(v["f"]) and c.cx == W / 2 and c.cy == H / 2


def test_depth_and_normal_maps_match_geometry(scene_dir, planned):
    """The ground top is the plane z = GROUND_Z: unprojecting its depth at pixel centres must land
    on that plane exactly (a distance-to-camera or NDC depth would miss by 1e-2..1e-1)."""
    _, views = _read_split(scene_dir, "train")
    ground = _mesh_ids(planned, "ground")
    spheres = _mesh_ids(planned, "noise_sphere", "glossy_sphere")
    P, Nrm = planned.points_clean, planned.normals
    n_checked = 0
    for v in views:
        depth, normal = np.load(v["depth_path"]), np.load(v["normal_path"])
        i, j, _, _, z, inside = _project(v, P)
        d = depth[j, i]
        # pixel centre on the ground plane: normal map says +z and depth near the point's z
        g = ground & inside & (normal[j, i, 2] > 0.9999) & (np.abs(d - z) < 0.2)
        assert g.sum() > 0.25 * (ground & inside).sum()
        # unproject the pixel centre with the JSON camera (OpenCV axes)
        xc = np.stack([(i[g] + 0.5 - W / 2) / v["f"] * d[g], (j[g] + 0.5 - H / 2) / v["f"] * d[g], d[g]], 1)
        Xw = (xc - v["w2c"][:3, 3]) @ v["w2c"][:3, :3]
        assert np.abs(Xw[:, 2] - GROUND_Z).max() < 1e-4
        n_checked += g.sum()
        # general, for every surface: the pixel centre's 3D point (from the depth map) and its
        # normal (from the normal map) define a tangent plane, which the surface points in that
        # pixel lie on (exactly for flat parts, up to curvature x footprint^2 on curved ones).
        # A distance-to-camera depth would put them ~0.03 off the plane in the median.
        vis = inside & (d > 0) & (np.abs(d - z) < 0.2) & ((normal[j, i] * Nrm).sum(1) > 0.95)
        assert vis.mean() > 0.2
        xc_all = np.stack([(i + 0.5 - W / 2) / v["f"] * d, (j + 0.5 - H / 2) / v["f"] * d, d], 1)
        X_all = (xc_all - v["w2c"][:3, 3]) @ v["w2c"][:3, :3]
        off_plane = np.abs(((P - X_all) * normal[j, i]).sum(1))[vis]
        assert np.median(off_plane) < 1e-4 and np.percentile(off_plane, 90) < 6e-3
        # sphere normals in the map agree with the analytic normals of the visible points
        s = spheres & vis & (d > 0)
        if s.sum() >= 5:
            cos = (normal[j[s], i[s]] * Nrm[s]).sum(1)
            assert np.median(cos) > 0.98
    assert n_checked > 1000


# ------------------------------------------------------------------ determinism
def _payload(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "scene.json"}


def test_deterministic(scene_dir, tmp_path):
    again = tmp_path / "again"
    generate_scene(SynthConfig(again, **SMALL))
    a, b = _payload(scene_dir), _payload(again)
    assert a.keys() == b.keys() and len(a) == 3 + 2 + 8 * 3  # transforms x3, points3d + mesh_gt, views
    assert all(a[k] == b[k] for k in a)
    other = tmp_path / "other"
    generate_scene(SynthConfig(other, **{**SMALL, "seed": 4}))
    c = _payload(other)
    assert c["train/r_0.png"] != a["train/r_0.png"]
    assert c["points3d.ply"] != a["points3d.ply"]
    assert c["mesh_gt.ply"] != a["mesh_gt.ply"]  # the layout is seeded too
    ia = np.asarray(Image.open(scene_dir / "train/r_0.png")).astype(float)
    ic = np.asarray(Image.open(other / "train/r_0.png")).astype(float)
    assert np.abs(ia - ic).mean() > 5.0  # a different scene/camera, not a few flipped bits


# ------------------------------------------------------------------ views
def test_test_views_are_novel(scene_dir):
    _, train = _read_split(scene_dir, "train")
    _, test = _read_split(scene_dir, "test")
    ct = np.array([v["c2w"][:3, 3] for v in train]) / 4.0
    cs = np.array([v["c2w"][:3, 3] for v in test]) / 4.0
    ang = np.degrees(np.arccos(np.clip(cs @ ct.T, -1, 1)))
    tt = np.degrees(np.arccos(np.clip(ct @ ct.T, -1, 1))) + np.eye(len(ct)) * 1e3
    spacing = np.median(tt.min(1))
    assert ang.min(1).min() > 0.35 * spacing, (ang.min(1), spacing)
    for s in test:
        for t in train:
            assert np.abs(s["rgba"] - t["rgba"]).mean() > 0.02


# ------------------------------------------------------------------ image content
def _composite(rgba):
    return rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])


def _interior(mask):
    """Pixels whose whole 3x3 neighbourhood is in ``mask``."""
    out = mask.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out &= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def test_images_have_high_frequency_content(tmp_path):
    """High-pass energy ``mean |I - box3x3(I)|``. On the flat ground (pixels whose normal-map
    neighbourhood is all +z) lighting is constant, so all of it is texture: measured ~0.095 with
    the textures, ~0.01-0.02 with a flat-coloured ground. Over all covered pixels: ~0.08."""
    out = tmp_path / "hf"
    generate_scene(SynthConfig(out, width=64, height=64, num_train=3, num_test=0, num_points=10, seed=1,
                               depth_normals=True))
    _, views = _read_split(out, "train")
    for v in views:
        img = _composite(v["rgba"])
        blur = sum(np.roll(np.roll(img, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9.0
        hp = np.abs(img - blur).mean(-1)
        covered = _interior(v["rgba"][..., 3] == 1)
        flat_up = _interior(np.load(v["normal_path"])[..., 2] > 0.9999)
        assert covered.sum() > 500 and hp[covered].mean() > 0.05, hp[covered].mean()
        assert flat_up.sum() > 200 and hp[flat_up].mean() > 0.05, hp[flat_up].mean()


def test_view_dependent_highlight(scene_dir, planned):
    """Blinn-Phong: the same glossy surface point, seen in two views, has clearly different colours,
    and is brighter than its (view-independent) diffuse colour in some view."""
    ply = PlyData.read(scene_dir / "points3d.ply")["vertex"]
    diffuse = np.stack([ply["red"], ply["green"], ply["blue"]], 1) / 255.0
    glossy = _mesh_ids(planned, "glossy_sphere", "glossy_torus")
    _, views = _read_split(scene_dir, "train")
    obs = np.full((len(views), len(glossy), 3), np.nan)
    for k, v in enumerate(views):
        depth = np.load(v["depth_path"])
        i, j, _, _, z, inside = _project(v, planned.points_clean)
        seen = glossy & inside & (np.abs(depth[j, i] - z) < 0.02) & (v["rgba"][j, i, 3] == 1)
        obs[k, seen] = v["rgba"][j[seen], i[seen], :3]
    lum = obs.mean(-1)
    twice = (~np.isnan(lum)).sum(0) >= 2
    assert twice.sum() > 20
    spread = np.nanmax(lum[:, twice], 0) - np.nanmin(lum[:, twice], 0)
    assert spread.max() > 0.25, spread.max()
    excess = (lum - diffuse.mean(-1)[None])[:, twice]
    assert np.nanmax(excess) > 0.25


# ------------------------------------------------------------------ point cloud
def test_point_cloud(scene_dir, planned):
    v = PlyData.read(scene_dir / "points3d.ply")["vertex"]
    assert v.count == SMALL["num_points"]
    for name in ("x", "y", "z"):
        assert v[name].dtype == np.float32
    for name in ("red", "green", "blue"):
        assert v[name].dtype == np.uint8
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    rgb = np.stack([v["red"], v["green"], v["blue"]], 1) / 255.0
    noise = xyz - planned.points_clean
    assert noise.std() == pytest.approx(0.01, rel=0.05)
    assert np.abs(noise.mean(0)).max() < 1e-3
    assert np.all(np.abs(xyz) < 1.35)  # inside the 3DGS init cube (+ noise)
    assert len(np.unique(rgb, axis=0)) > 500  # textured colours, not a few flat ones
    # the cloud's colour is the rendered surface colour: compare at visible points (any view)
    _, views = _read_split(scene_dir, "train")
    errs, errs_shuffled, which = [], [], []
    shuffled = np.roll(rgb, 1234, 0)
    for vw in views:
        depth = np.load(vw["depth_path"])
        i, j, _, _, z, inside = _project(vw, planned.points_clean)
        seen = inside & (np.abs(depth[j, i] - z) < 0.01) & (vw["rgba"][j, i, 3] == 1)
        pix = vw["rgba"][j[seen], i[seen], :3]
        errs.append(np.abs(pix - rgb[seen]).mean(1))
        errs_shuffled.append(np.abs(pix - shuffled[seen]).mean(1))
        which.append(seen.nonzero()[0])
    errs, errs_shuffled, which = map(np.concatenate, (errs, errs_shuffled, which))
    assert len(errs) > 1000
    # A 32 px pixel averages the high-frequency textures over its footprint (0.09 scene units),
    # so single points differ from their pixel; overall the match must still beat random colours
    # clearly, and on the sphere with the lowest-frequency texture it must be close.
    assert np.median(errs) < 0.6 * np.median(errs_shuffled), (np.median(errs), np.median(errs_shuffled))
    smooth = _mesh_ids(planned, "noise_sphere")[which]
    assert smooth.sum() > 50 and np.median(errs[smooth]) < 0.06, np.median(errs[smooth])


# ------------------------------------------------------------------ rendering details
def test_gpu_box_filter_equals_numpy_mean(planned):
    from dpges.data.synth.render import SceneRenderer

    cam = planned.train[1]
    with SceneRenderer(planned.layout) as r:
        prem, alpha = r.render_color(cam, 3)
        big, big_a = r.render_color(cam.resized(3 * W, 3 * H), 1)
    ref = np.concatenate([big, big_a[..., None]], -1).reshape(H, 3, W, 3, 4).mean(axis=(1, 3))
    np.testing.assert_allclose(prem, ref[..., :3], atol=1e-6)
    np.testing.assert_allclose(alpha, ref[..., 3], atol=1e-6)
    assert set(np.unique(big_a)) <= {0.0, 1.0}


# ------------------------------------------------------------------ folder safety, CLI
def test_refuses_foreign_folder(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    cfg = SynthConfig(out, width=16, height=16, num_train=2, num_test=1, num_points=50)
    with pytest.raises(SynthError, match="notes.txt"):
        generate_scene(cfg)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    generate_scene(replace(cfg, overwrite=True))
    assert (out / "notes.txt").read_text() == "keep me" and (out / "train/r_1.png").is_file()


def test_rerun_replaces_own_output(tmp_path):
    out = tmp_path / "s"
    base = SynthConfig(out, width=16, height=16, num_train=4, num_test=2, num_points=50, depth_normals=True)
    generate_scene(base)
    generate_scene(replace(base, num_train=2, num_test=1, depth_normals=False))  # no overwrite needed
    assert sorted(p.name for p in (out / "train").iterdir()) == ["r_0.png", "r_1.png"]
    assert sorted(p.name for p in (out / "test").iterdir()) == ["r_0.png"]
    assert not list(out.rglob(".synth-tmp-*"))
    (out / "train" / "extra.png").write_bytes(b"x")
    with pytest.raises(SynthError, match="train/extra.png"):
        generate_scene(base)


def test_bad_config_and_no_egl(tmp_path, monkeypatch, capsys):
    with pytest.raises(SynthError, match="--width"):
        generate_scene(SynthConfig(tmp_path / "a", width=0))
    with pytest.raises(SynthError, match="--point-noise"):
        generate_scene(SynthConfig(tmp_path / "a", point_noise=float("nan")))
    with pytest.raises(SynthError, match="--samples"):
        generate_scene(SynthConfig(tmp_path / "a", samples=0))
    (tmp_path / "file").write_text("")
    with pytest.raises(SynthError, match="not a folder"):
        generate_scene(SynthConfig(tmp_path / "file"))
    assert run_synth(SynthConfig(tmp_path / "a", num_train=0)) == 2
    assert "--num-train" in capsys.readouterr().err

    import moderngl

    def no_egl(*a, **k):
        raise RuntimeError("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(SynthError, match="EGL.*libegl1"):
        generate_scene(SynthConfig(tmp_path / "b", width=16, height=16, num_train=1, num_test=0))


def test_run_synth_prints_summary_and_help_docs(tmp_path, capsys):
    assert run_synth(SynthConfig(tmp_path / "s", width=16, height=16, num_train=2, num_test=1, num_points=100)) == 0
    out = capsys.readouterr().out
    for word in ("glossy_torus", "2 train + 1 test", "16x16", "100 in points3d.ply", "time"):
        assert word in out
    from dpges.configs import field_docs

    docs = field_docs(SynthConfig)
    assert all(docs.get(f.name) for f in fields(SynthConfig))
