"""Camera convention: round trips between conventions, known points -> known pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import PIL.Image  # noqa: F401  (before pycolmap; see dpges.data.colmap_reader)
import pycolmap

from dpges.data.camera import Camera


def _random_camera(rng: np.random.Generator, **kw) -> Camera:
    R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    t = rng.normal(size=3)
    return Camera(R=R, t=t, fx=rng.uniform(50, 200), fy=rng.uniform(50, 200), cx=rng.uniform(20, 40),
                  cy=rng.uniform(10, 30), width=64, height=48, **kw)


def _blender_c2w(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """A Blender camera-to-world built by hand: camera -z looks at target, +y is up."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = right, cam_up, back, eye
    return M


def test_blender_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        c2w = np.eye(4)
        c2w[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        c2w[:3, 3] = rng.normal(size=3) * 3
        cam = Camera.from_nerf_synthetic(c2w, 0.7, 80, 60)
        np.testing.assert_allclose(cam.to_nerf_synthetic(), c2w, atol=1e-12)
        # Centre and viewing direction: Blender looks along -z of its c2w.
        np.testing.assert_allclose(cam.center, c2w[:3, 3], atol=1e-12)
        np.testing.assert_allclose(cam.R[2], -c2w[:3, 2], atol=1e-12)


def test_colmap_round_trip_and_quaternion_order():
    rng = np.random.default_rng(1)
    for _ in range(20):
        cam = _random_camera(rng)
        q, t = cam.to_colmap()
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        back = Camera.from_colmap(q, t, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
        np.testing.assert_allclose(back.R, cam.R, atol=1e-12)
        np.testing.assert_allclose(back.t, cam.t, atol=1e-12)
        # pycolmap's own rotation of this quaternion (it stores x, y, z, w) must equal R.
        R_pc = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
        np.testing.assert_allclose(R_pc, cam.R, atol=1e-9)


def test_blender_to_colmap_to_blender():
    rng = np.random.default_rng(2)
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.random(random_state=3).as_matrix()
    c2w[:3, 3] = rng.normal(size=3)
    cam = Camera.from_nerf_synthetic(c2w, 0.9, 100, 100)
    q, t = cam.to_colmap()
    cam2 = Camera.from_colmap(q, t, cam.fx, cam.fy, cam.cx, cam.cy, 100, 100)
    np.testing.assert_allclose(cam2.to_nerf_synthetic(), c2w, atol=1e-12)


def test_known_point_blender():
    # Camera 4 units in front of the origin on -y, looking at it, world +z up.
    W, H, angle = 100, 80, 2 * math.atan(0.5)  # fx = 0.5 W / tan(angle/2) = W
    cam = Camera.from_nerf_synthetic(_blender_c2w((0, -4, 0), (0, 0, 0)), angle, W, H)
    assert cam.fx == pytest.approx(100.0) and cam.fy == pytest.approx(100.0)
    assert cam.fov_x == pytest.approx(angle)
    pts = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.5], [0.2, 2.0, -0.3]])
    uv, depth = cam.project(pts)
    # Origin -> the image centre (50, 40): the corner shared by pixels 49/50 and 39/40.
    # +x world is to the right (larger u), +z world is up (smaller v); depth = distance along y.
    expected_uv = [[50, 40], [50 + 100 * 0.5 / 4, 40], [50, 40 - 100 * 0.5 / 4], [50 + 100 * 0.2 / 6, 40 + 100 * 0.3 / 6]]
    np.testing.assert_allclose(uv, expected_uv, atol=1e-9)
    np.testing.assert_allclose(depth, [4, 4, 4, 6], atol=1e-12)


def test_known_point_colmap():
    # COLMAP identity rotation, camera 5 units behind the world origin along +z.
    cam = Camera.from_colmap([1, 0, 0, 0], [0, 0, 5], 100.0, 120.0, 32.0, 24.0, 64, 48)
    uv, depth = cam.project(np.array([[1.0, 2.0, 0.0], [0.0, 0.0, 5.0]]))
    np.testing.assert_allclose(uv, [[32 + 100 * 1 / 5, 24 + 120 * 2 / 5], [32, 24]], atol=1e-12)
    np.testing.assert_allclose(depth, [5, 10])


def test_projection_matches_pycolmap():
    rng = np.random.default_rng(4)
    for _ in range(5):
        cam = _random_camera(rng)
        X = rng.normal(size=(50, 3)) + cam.center + 4 * cam.R[2]  # in front of the camera
        uv, depth = cam.project(X)
        pc = pycolmap.Camera(camera_id=1, model="PINHOLE", width=cam.width, height=cam.height,
                             params=[cam.fx, cam.fy, cam.cx, cam.cy])
        q, t = cam.to_colmap()
        rig = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), t)
        Xc = (rig.matrix()[:, :3] @ X.T).T + rig.matrix()[:, 3]
        uv_pc = pc.img_from_cam(Xc)
        np.testing.assert_allclose(uv, uv_pc, atol=1e-8)
        np.testing.assert_allclose(depth, Xc[:, 2], atol=1e-12)


def test_unproject_inverts_project_numpy_and_torch():
    rng = np.random.default_rng(5)
    cam = _random_camera(rng)
    X = rng.normal(size=(100, 3)) + cam.center + 3 * cam.R[2]
    uv, d = cam.project(X)
    np.testing.assert_allclose(cam.unproject(uv, d), X, atol=1e-10)
    Xt = torch.tensor(X, dtype=torch.float64)
    uvt, dt = cam.project(Xt)
    assert isinstance(uvt, torch.Tensor) and uvt.dtype == torch.float64 and uvt.shape == (100, 2)
    np.testing.assert_allclose(uvt.numpy(), uv, atol=1e-10)
    np.testing.assert_allclose(cam.unproject(uvt, dt).numpy(), X, atol=1e-10)
    uv32, _ = cam.project(Xt.float())
    assert uv32.dtype == torch.float32


def test_scaled_uses_pixel_edge_convention():
    rng = np.random.default_rng(6)
    cam = _random_camera(rng)
    X = rng.normal(size=(10, 3)) + cam.center + 3 * cam.R[2]
    uv, _ = cam.project(X)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (32, 24)
    uv2, _ = half.project(X)
    # Pixel edges scale with the image: continuous coordinates simply halve.
    np.testing.assert_allclose(uv2, uv * 0.5, atol=1e-10)
    r = cam.resized(100, 30)
    uv3, _ = r.project(X)
    np.testing.assert_allclose(uv3, uv * [100 / 64, 30 / 48], atol=1e-10)


def test_look_at_and_matrices():
    cam = Camera.look_at([0, -5, 1], [0, 0, 1], [0, 0, 1], 50, 50, 32, 24, 64, 48)
    uv, d = cam.project(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [1.0, 0.0, 1.0]]))
    np.testing.assert_allclose(uv[0], [32, 24], atol=1e-12)
    assert uv[1, 1] < 24  # world up is image up
    assert uv[2, 0] > 32  # world +x is to the right seen from -y
    np.testing.assert_allclose(d, [5, 5, 5], atol=1e-12)
    np.testing.assert_allclose(cam.world_to_camera() @ cam.camera_to_world(), np.eye(4), atol=1e-12)
    vm = cam.viewmat(dtype=torch.float64)
    assert vm.shape == (4, 4) and vm.dtype == torch.float64
    np.testing.assert_allclose(vm.numpy(), cam.world_to_camera())
    np.testing.assert_allclose(cam.K_tensor().numpy(), np.array([[50, 0, 32], [0, 50, 24], [0, 0, 1]]))
    assert cam.fov_y == pytest.approx(2 * math.atan(24 / 50))
    with pytest.raises(ValueError, match="parallel"):
        Camera.look_at([0, 0, 5], [0, 0, 0], [0, 0, 1], 50, 50, 32, 24, 64, 48)


def test_invalid_cameras_are_rejected():
    with pytest.raises(ValueError, match="proper rotation"):
        Camera(R=np.diag([1.0, 1.0, -1.0]), t=np.zeros(3), fx=1, fy=1, cx=0, cy=0, width=4, height=4)
    with pytest.raises(ValueError, match="proper rotation"):
        Camera(R=2 * np.eye(3), t=np.zeros(3), fx=1, fy=1, cx=0, cy=0, width=4, height=4)
    with pytest.raises(ValueError, match="focal"):
        Camera(R=np.eye(3), t=np.zeros(3), fx=0, fy=1, cx=0, cy=0, width=4, height=4)
    with pytest.raises(ValueError, match="finite"):
        Camera(R=np.eye(3), t=[0, np.nan, 0], fx=1, fy=1, cx=0, cy=0, width=4, height=4)
    with pytest.raises(ValueError, match="width/height"):
        Camera(R=np.eye(3), t=np.zeros(3), fx=1, fy=1, cx=0, cy=0, width=0, height=4)
    with pytest.raises(ValueError, match="shape"):
        Camera(R=np.eye(3), t=np.zeros(3), fx=1, fy=1, cx=0, cy=0, width=4, height=4).project(np.zeros((3,)))
