"""The popping metric (``dpges.eval.temporal``, ``dpges bench popping``): the exact-flow warp on an
analytic plane, its occlusion test, temporal FLIP on static and flickering sequences, and an
end-to-end run on a tiny procedural model (small images, the torch reference rasterizer so no
kernel build is needed)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from dpges.data.camera import Camera
from dpges.eval.temporal import curve_summary, pair_flip, temporal_flip, warp_to

W, H, F = 48, 40, 45.0


def _cam(eye, target=(0.0, 0.0, 0.0), w=W, h=H, f=F) -> Camera:
    return Camera.look_at(eye, target, [0.0, 0.0, 1.0], f, f, w / 2, h / 2, w, h)


def _plane_hits(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H,W) of the world plane z = 0 (0 where the ray misses it) and the hit points (H,W,3)."""
    jj, ii = np.meshgrid(np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5, indexing="ij")
    ray_cam = np.stack([(ii - cam.cx) / cam.fx, (jj - cam.cy) / cam.fy, np.ones_like(ii)], -1)  # z = 1
    ray_w = ray_cam @ cam.R  # R^T r
    c = cam.center
    with np.errstate(divide="ignore"):
        z = -c[2] / ray_w[..., 2]  # view-space z, since the camera ray has z = 1
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    return z, c + z[..., None] * ray_w


def _texture(X: np.ndarray) -> np.ndarray:
    """A smooth colour on the plane (values in [0.2, 0.8])."""
    x, y = X[..., 0], X[..., 1]
    return np.stack([0.5 + 0.3 * np.sin(1.3 * x + 0.4) * np.cos(0.9 * y),
                     0.5 + 0.3 * np.cos(0.7 * x - 1.1 * y),
                     0.5 + 0.3 * np.sin(0.8 * y + 0.5 * x + 1.0)], -1)


def _plane_frame(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    z, X = _plane_hits(cam)
    rgb = np.where(z[..., None] > 0, _texture(X), 0.0)
    return rgb.astype(np.float32), z.astype(np.float32)


SRC = _cam([0.3, -1.2, 3.0])
DST = _cam([-0.4, -1.0, 2.8], target=[0.2, 0.1, 0.0])


def test_identity_warp_returns_the_source_exactly():
    rgb, z = _plane_frame(SRC)
    warped, valid = warp_to(rgb, z, SRC, SRC, z)
    assert valid.dtype == torch.bool and warped.shape == (H, W, 3) and warped.dtype == torch.float32
    assert bool(valid.all())  # the plane fills the view
    assert torch.equal(warped, torch.from_numpy(rgb))


def test_warp_of_a_plane_matches_the_analytic_destination():
    src_rgb, src_z = _plane_frame(SRC)
    dst_rgb, dst_z = _plane_frame(DST)
    warped, valid = warp_to(src_rgb, dst_z, SRC, DST, src_z)
    v = valid.numpy()
    assert v.mean() > 0.6  # most of the destination is seen by the source
    err = np.abs(warped.numpy() - dst_rgb)[v].max()
    # The only error left is bilinear interpolation of the source image: per channel at most
    # (f_xx + f_yy) / 8 in pixel units (the tensor-product bound); the second differences of the
    # image estimate those derivatives, times 1.5 for their variation within a pixel, plus float32.
    d2x = np.abs(src_rgb[:, 2:] - 2 * src_rgb[:, 1:-1] + src_rgb[:, :-2]).max()
    d2y = np.abs(src_rgb[2:] - 2 * src_rgb[1:-1] + src_rgb[:-2]).max()
    tol = 1.5 * (d2x + d2y) / 8 + 1e-6
    assert tol < 2e-3 and err <= tol
    assert np.abs(src_rgb - dst_rgb).max() > 50 * tol  # the motion is not negligible
    # the wrong source camera: the depth test rejects almost every pixel, and with the test off
    # the colours are far off (this check can fail)
    _, wv = warp_to(src_rgb, dst_z, DST, DST, src_z)
    assert wv.numpy().mean() < 0.1
    wrong, wv = warp_to(src_rgb, dst_z, DST, DST, src_z, abs_tol=math.inf)
    assert np.abs(wrong.numpy() - dst_rgb)[wv.numpy()].max() > 50 * tol


def test_near_object_in_the_source_invalidates_what_it_hides():
    src_rgb, src_z = _plane_frame(SRC)
    _, dst_z = _plane_frame(DST)
    r0, r1, c0, c1 = 12, 22, 16, 28  # a near object covers these source pixels
    occ_rgb, occ_z = src_rgb.copy(), src_z.copy()
    occ_rgb[r0:r1, c0:c1] = (1.0, 0.0, 0.0)
    occ_z[r0:r1, c0:c1] *= 0.7
    free, free_valid = warp_to(src_rgb, dst_z, SRC, DST, src_z)
    warped, valid = warp_to(occ_rgb, dst_z, SRC, DST, occ_z)
    # where each destination pixel lands in the source (pixel-index coordinates, centres at integers)
    _, X = _plane_hits(DST)
    uv, _ = SRC.project(X.reshape(-1, 3))
    px, py = (uv[:, 0] - 0.5).reshape(H, W), (uv[:, 1] - 0.5).reshape(H, W)
    hidden = (px >= c0) & (px <= c1 - 1) & (py >= r0) & (py <= r1 - 1)  # a bilinear tap lies on the object
    clear = (px < c0 - 1) | (px >= c1) | (py < r0 - 1) | (py >= r1)  # no tap on the object
    fv, vv = free_valid.numpy(), valid.numpy()
    assert hidden.sum() > 40 and (hidden & fv).sum() == hidden.sum()  # visible without the object
    assert not vv[hidden].any()
    keep = clear & fv
    assert keep.sum() > 500 and vv[keep].all()
    assert torch.equal(warped[torch.from_numpy(keep)], free[torch.from_numpy(keep)])


def test_invalid_when_no_surface_or_outside_the_source():
    src_rgb, src_z = _plane_frame(SRC)
    _, dst_z = _plane_frame(DST)
    dst_z[:5] = 0.0  # no surface there
    _, valid = warp_to(src_rgb, dst_z, SRC, DST, src_z)
    assert not valid[:5].any()
    away = _cam([3.0, 3.0, 2.5], target=[3.0, 5.0, 0.0])  # looks at another part of the plane
    _, az = _plane_frame(away)
    _, valid = warp_to(src_rgb, az, SRC, away, src_z)
    assert not valid.any()
    with pytest.raises(ValueError, match="camera is 48x40"):
        warp_to(src_rgb[:-1], dst_z, SRC, DST, src_z[:-1])


def _path(n: int) -> list[Camera]:
    return [_cam([0.3 - 0.05 * t, -1.2 + 0.03 * t, 3.0 - 0.02 * t], target=[0.02 * t, 0.0, 0.0]) for t in range(n)]


def test_temporal_flip_of_a_static_camera_is_zero():
    rgb, z = _plane_frame(SRC)
    for k in (1, 2):
        curve = temporal_flip([rgb] * 4, [z] * 4, [SRC] * 4, k)
        assert curve == [0.0] * (4 - k)
    assert temporal_flip([rgb] * 2, [z] * 2, [SRC] * 2, 7) == []


def test_injected_flicker_scores_higher():
    cams = _path(5)
    frames, depths = zip(*(_plane_frame(c) for c in cams))
    clean = temporal_flip(list(frames), list(depths), cams, 1)
    flick = list(frames)
    flick[2] = flick[2].copy()
    flick[2][10:24, 14:30] = 1.0 - flick[2][10:24, 14:30]  # one frame's colours change in a region
    dirty = temporal_flip(flick, list(depths), cams, 1)
    assert len(clean) == len(dirty) == 4 and all(math.isfinite(v) for v in clean + dirty)
    assert max(clean) < 0.05  # consistent frames: only the bilinear resampling differs
    # the pairs (1, 2) and (2, 3) see the flicker, the others are unchanged
    assert dirty[0] == clean[0] and dirty[3] == clean[3]
    assert dirty[1] > clean[1] + 0.02 and dirty[2] > clean[2] + 0.02
    assert curve_summary(dirty)["mean"] > curve_summary(clean)["mean"] + 0.01


def test_pair_without_valid_pixels_is_skipped_and_counted():
    rgb, z = _plane_frame(SRC)
    empty = np.zeros_like(z)
    assert math.isnan(pair_flip(rgb, z, rgb, empty, SRC, SRC))
    assert curve_summary([0.5, math.nan, 0.25]) == {"mean": 0.375, "pairs": 2, "skipped": 1}
    with pytest.raises(ValueError, match=r"outside \[0, 1\]"):
        pair_flip(rgb * 2, z, rgb, z, SRC, SRC)


def test_interpolated_path_keeps_keys_and_interpolates_between():
    from scipy.spatial.transform import Rotation

    from dpges.render.offline import interpolated_path

    a, b = _cam([0.0, -3.0, 2.0]), _cam([2.0, -2.0, 2.0], w=64, h=64, f=60.0)
    path = interpolated_path([a, b], 3)
    assert len(path) == 5 and [c.image_name for c in path] == [f"path_{i:04d}" for i in range(5)]
    assert all((c.width, c.height, c.fx) == (W, H, F) for c in path)  # the first camera's intrinsics
    for key, cam in ((a, path[0]), (b, path[-1])):
        np.testing.assert_allclose(cam.R, key.R, atol=1e-12)
        np.testing.assert_allclose(cam.center, key.center, atol=1e-12)
    np.testing.assert_allclose(path[2].center, (a.center + b.center) / 2, atol=1e-12)
    # equal rotation steps along the path (a slerp), a quarter of the total each
    total = (Rotation.from_matrix(a.R.T).inv() * Rotation.from_matrix(b.R.T)).magnitude()
    steps = [(Rotation.from_matrix(p.R.T).inv() * Rotation.from_matrix(q.R.T)).magnitude()
             for p, q in zip(path, path[1:])]
    np.testing.assert_allclose(steps, total / 4, rtol=1e-9)
    assert len(interpolated_path([a, b, a], 0)) == 3
    with pytest.raises(ValueError, match="at least 2"):
        interpolated_path([a], 3)


# ---------------------------------------------------------------------------- end to end
SIZE = 32
ANGLE = 0.9


def _write_scene(root, test_eyes):
    """A NeRF-Synthetic folder around the procedural scene (grey images: only the cameras matter)."""
    fx = 0.5 * SIZE / math.tan(0.5 * ANGLE)
    root.mkdir(parents=True)
    for split, eyes in (("train", [[3.0, 0.0, 1.5]]), ("test", test_eyes)):
        (root / split).mkdir()
        frames = []
        for k, eye in enumerate(eyes):
            cam = Camera.look_at(eye, [0.0, 0.0, 0.2], [0, 0, 1], fx, fx, SIZE / 2, SIZE / 2, SIZE, SIZE)
            Image.fromarray(np.full((SIZE, SIZE, 4), 128, np.uint8), "RGBA").save(root / split / f"r_{k}.png")
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": cam.to_nerf_synthetic().tolist()})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": ANGLE, "frames": frames}))
    return root


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """The procedural model (DP-GES settings) and the same primitives in GES mode."""
    from dpges.eval.fps import procedural_model
    from dpges.scene.ply import save_ply
    from dpges.scene.settings import RenderSettings

    root = tmp_path_factory.mktemp("popping")
    m = procedural_model(300, 1000, seed=1)
    a = save_ply(root / "dpges" / "model.ply", m)
    m.settings = RenderSettings.ges(background=(1.0, 1.0, 1.0))
    b = save_ply(root / "ges" / "model.ply", m)
    return a, b


def _cfg(models, data, out, **kw):
    from dpges.bench.popping import PoppingConfig

    return PoppingConfig(models=tuple(models), data=data, out=out, backend="torch", progress=False, **kw)


def test_run_popping_writes_curves_for_each_offset(models, tmp_path, capsys):
    from dpges.bench.popping import run_popping

    eyes = [[3.0 * math.cos(a), 3.0 * math.sin(a), 1.6] for a in (0.0, 0.2, 0.4)]
    data = _write_scene(tmp_path / "scene", eyes)
    out = tmp_path / "res" / "popping.json"
    assert run_popping(_cfg(models, data, out, between=6, poses=2)) == 0  # the first 2 of 3 poses
    doc = json.loads(out.read_text())
    assert doc["path"]["frames"] == 8 and doc["path"]["between"] == 6 and len(doc["path"]["poses"]) == 2
    assert (doc["path"]["width"], doc["path"]["height"]) == (SIZE, SIZE) and doc["offsets"] == [1, 7]
    assert [r["model"] for r in doc["models"]] == [str(p) for p in models]
    for row in doc["models"]:
        for k in (1, 7):
            res = row["offsets"][str(k)]
            assert len(res["curve"]) == 8 - k and res["pairs"] + res["skipped"] == 8 - k
            assert res["skipped"] == 0  # the objects fill enough of every frame
            assert all(0.0 <= v < 1.0 for v in res["curve"])
            assert res["mean"] == pytest.approx(sum(res["curve"]) / len(res["curve"]))
    printed = capsys.readouterr().out
    assert "FLIP@1" in printed and "FLIP@7" in printed and "skipped pairs" in printed and str(out) in printed


def test_static_path_scores_zero(models, tmp_path):
    from dpges.bench.popping import run_popping

    data = _write_scene(tmp_path / "scene", [[3.0, 0.5, 1.6]] * 8)  # one pose, eight times
    out = tmp_path / "popping.json"
    assert run_popping(_cfg(models[:1], data, out, between=0, poses=8)) == 0
    (row,) = json.loads(out.read_text())["models"]
    assert row["offsets"]["1"]["curve"] == [0.0] * 7 and row["offsets"]["7"]["curve"] == [0.0]
    assert row["offsets"]["1"]["mean"] == 0.0 and row["offsets"]["7"]["skipped"] == 0


def test_clear_errors(models, tmp_path, capsys):
    from dpges.bench.popping import main, run_popping
    from dpges.configs import OptionError
    from dpges.data.dataset import DatasetError

    data = _write_scene(tmp_path / "one", [[3.0, 0.5, 1.6]])
    missing = tmp_path / "nope" / "model.ply"
    with pytest.raises(OptionError, match=rf"MODELS {missing}: no such file or folder"):
        run_popping(_cfg([missing], data, tmp_path / "p.json"))
    assert main([str(missing), "--data", str(data)]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    with pytest.raises(DatasetError, match=r"has 1 test view\(s\).*needs at least 2"):
        run_popping(_cfg(models[:1], data, tmp_path / "p.json"))
    two = _write_scene(tmp_path / "two", [[3.0, 0.5, 1.6], [3.0, 0.6, 1.6]])
    with pytest.raises(OptionError, match=r"--offsets 7: the path has only 2 frames"):
        run_popping(_cfg(models[:1], two, tmp_path / "p.json", between=0))
    with pytest.raises(OptionError, match=r"ending in \.json"):
        run_popping(_cfg(models[:1], two, tmp_path / "p.txt"))
    assert not (tmp_path / "p.json").exists()
