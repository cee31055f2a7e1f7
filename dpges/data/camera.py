"""The one camera type of dpges, and conversions at the edges.

Convention (docs/METHOD.md §14.1):

* ``R``, ``t`` map world to camera: ``x_cam = R @ x_world + t``.
* Camera axes are OpenCV's: +x right, +y down, +z forward (into the scene).
* Intrinsics ``fx, fy, cx, cy`` are in pixels. Pixel ``(i, j)`` (column ``i``, row ``j``) covers
  ``[i, i+1) x [j, j+1)`` and its centre is at ``(i + 0.5, j + 0.5)`` (COLMAP and ``gl_FragCoord``
  convention). A principal point ``cx = W/2`` is therefore the exact image centre.
* Depth is the view-space ``z``.

Readers convert into this convention once (``from_nerf_synthetic``, ``from_colmap``); nothing
downstream converts again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Union

import numpy as np
import torch
from scipy.spatial.transform import Rotation

ArrayLike = Union[np.ndarray, torch.Tensor]

# OpenGL/Blender camera axes (+x right, +y up, +z backward) -> OpenCV axes (+y down, +z forward):
# flip the y and z camera axes. The matrix is its own inverse.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _orthonormalize(R: np.ndarray, what: str, tol: float = 1e-3) -> np.ndarray:
    """Nearest rotation to ``R`` (polar decomposition via SVD).

    Rejects matrices that are far from a rotation (scaled, sheared or mirrored), because they
    mean the input uses some other convention, not rounding noise.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"{what}: rotation must be a finite 3x3 matrix, got shape {R.shape}")
    U, S, Vt = np.linalg.svd(R)
    if np.max(np.abs(S - 1.0)) > tol or np.linalg.det(R) <= 0:
        raise ValueError(
            f"{what}: rotation part is not a proper rotation (singular values {S.round(6).tolist()}, "
            f"det {np.linalg.det(R):.6f}); a camera pose must be rigid (no scale, no mirror)"
        )
    return U @ Vt


@dataclass(eq=False)
class Camera:
    """A pinhole camera: world->camera pose in OpenCV axes plus pixel intrinsics.

    Projection of a world point ``X``: ``x = R X + t``; ``u = fx x/z + cx``, ``v = fy y/z + cy``,
    depth ``= z``. ``(u, v)`` is in the continuous pixel frame whose pixel centres are at
    ``integer + 0.5``.
    """

    R: np.ndarray
    """(3, 3) float64 world->camera rotation (OpenCV axes)."""
    t: np.ndarray
    """(3,) float64 translation; ``x_cam = R @ x_world + t``."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float = 0.01
    far: float = 1000.0
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    image_name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    """Free-form extras from the reader (e.g. the COLMAP image id); never used for maths."""

    def __post_init__(self) -> None:
        what = f"Camera({self.image_name!r})" if self.image_name else "Camera"
        self.R = _orthonormalize(self.R, what)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if self.t.shape != (3,) or not np.all(np.isfinite(self.t)):
            raise ValueError(f"{what}: t must be 3 finite numbers, got {self.t!r}")
        for name in ("fx", "fy", "cx", "cy", "near", "far"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"{what}: {name} must be finite, got {v}")
            setattr(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"{what}: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"{what}: width/height must be positive integers, got {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)
        if not 0 < self.near < self.far:
            raise ValueError(f"{what}: need 0 < near < far, got near={self.near}, far={self.far}")
        bg = tuple(float(c) for c in self.background)
        if len(bg) != 3:
            raise ValueError(f"{what}: background must be 3 floats, got {self.background!r}")
        self.background = bg  # type: ignore[assignment]

    # ------------------------------------------------------------------ pose / intrinsics
    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, ``C = -R^T t``."""
        return -self.R.T @ self.t

    def world_to_camera(self) -> np.ndarray:
        """(4, 4) float64 ``[[R, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    def camera_to_world(self) -> np.ndarray:
        """(4, 4) float64 inverse of :meth:`world_to_camera` (OpenCV camera axes)."""
        M = np.eye(4)
        M[:3, :3] = self.R.T
        M[:3, 3] = self.center
        return M

    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def viewmat(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(4, 4) torch world->camera matrix."""
        return torch.as_tensor(self.world_to_camera(), dtype=dtype, device=device)

    def K_tensor(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(3, 3) torch intrinsic matrix."""
        return torch.as_tensor(self.K(), dtype=dtype, device=device)

    @property
    def fov_x(self) -> float:
        """Horizontal field of view in radians, ``2 atan(W / (2 fx))``."""
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    @property
    def fov_y(self) -> float:
        """Vertical field of view in radians, ``2 atan(H / (2 fy))``."""
        return 2.0 * math.atan(0.5 * self.height / self.fy)

    # ------------------------------------------------------------------ projection
    def project(self, points: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """Project world points to pixels.

        Args:
            points: (N, 3) world points, numpy or torch.
        Returns:
            ``uv`` (N, 2) with ``u = fx x/z + cx``, ``v = fy y/z + cy`` and ``depth`` (N,) = view
            ``z``; same array type (and torch dtype/device) as the input. Points behind the camera
            are projected too (their depth is <= 0); callers mask them.
        """
        if isinstance(points, torch.Tensor):
            R = torch.as_tensor(self.R, dtype=points.dtype, device=points.device)
            t = torch.as_tensor(self.t, dtype=points.dtype, device=points.device)
        else:
            points = np.asarray(points, dtype=np.float64)
            R, t = self.R, self.t
        if points.ndim != 2 or points.shape[-1] != 3:
            raise ValueError(f"project: points must have shape (N, 3), got {tuple(points.shape)}")
        x = points @ R.T + t
        z = x[:, 2]
        u = self.fx * x[:, 0] / z + self.cx
        v = self.fy * x[:, 1] / z + self.cy
        stack = torch.stack if isinstance(points, torch.Tensor) else np.stack
        return stack([u, v], -1), z

    def unproject(self, uv: ArrayLike, depth: ArrayLike) -> ArrayLike:
        """Inverse of :meth:`project`.

        Args:
            uv: (N, 2) pixel coordinates (centres at integer + 0.5).
            depth: (N,) view-space z.
        Returns:
            (N, 3) world points ``R^T (z K^-1 [u, v, 1] - t)``; numpy or torch like ``uv``.
        """
        is_torch = isinstance(uv, torch.Tensor)
        if is_torch:
            depth = torch.as_tensor(depth, dtype=uv.dtype, device=uv.device)
            R = torch.as_tensor(self.R, dtype=uv.dtype, device=uv.device)
            t = torch.as_tensor(self.t, dtype=uv.dtype, device=uv.device)
        else:
            uv = np.asarray(uv, dtype=np.float64)
            depth = np.asarray(depth, dtype=np.float64)
            R, t = self.R, self.t
        if uv.ndim != 2 or uv.shape[-1] != 2 or depth.shape != uv.shape[:1]:
            raise ValueError(
                f"unproject: need uv (N, 2) and depth (N,), got {tuple(uv.shape)} and {tuple(depth.shape)}"
            )
        x = (uv[:, 0] - self.cx) / self.fx * depth
        y = (uv[:, 1] - self.cy) / self.fy * depth
        stack = torch.stack if is_torch else np.stack
        cam = stack([x, y, depth], -1)
        return (cam - t) @ R

    # ------------------------------------------------------------------ resizing
    def resized(self, width: int, height: int) -> "Camera":
        """The same camera for an image resampled to ``width x height``.

        With pixel-edge coordinates a resize is an exact per-axis scale:
        ``fx, cx *= width / W`` and ``fy, cy *= height / H``.
        """
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            cx=self.cx * sx,
            fy=self.fy * sy,
            cy=self.cy * sy,
            width=int(width),
            height=int(height),
            meta=dict(self.meta),
        )

    def scaled(self, factor: float) -> "Camera":
        """Camera for the image resized by ``factor`` (``0.5`` halves it).

        The new size is ``round(W f) x round(H f)``; intrinsics are scaled by the exact ratio of
        the new to the old size on each axis (see :meth:`resized`).
        """
        if not factor > 0:
            raise ValueError(f"scaled: factor must be positive, got {factor}")
        return self.resized(max(1, round(self.width * factor)), max(1, round(self.height * factor)))

    # ------------------------------------------------------------------ conversions
    @classmethod
    def from_nerf_synthetic(
        cls,
        c2w: ArrayLike,
        camera_angle_x: float,
        width: int,
        height: int,
        camera_angle_y: float | None = None,
        **kw: Any,
    ) -> "Camera":
        """From a NeRF-Synthetic frame: Blender/OpenGL camera-to-world (camera looks along -z,
        +y up) and the horizontal field of view.

        ``fx = W / (2 tan(camera_angle_x / 2))`` with the *actual* image width, so downscaled
        copies of the dataset need no edits; ``fy = fx`` unless ``camera_angle_y`` is given;
        principal point at the image centre ``(W/2, H/2)``.
        """
        c2w = np.asarray(c2w, dtype=np.float64)
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
        if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
            raise ValueError(f"from_nerf_synthetic: c2w must be a finite 4x4 matrix, got shape {c2w.shape}")
        if not 0 < camera_angle_x < math.pi:
            raise ValueError(f"from_nerf_synthetic: camera_angle_x must be in (0, pi), got {camera_angle_x}")
        c2w_cv = c2w @ _GL_TO_CV
        Rc2w = _orthonormalize(c2w_cv[:3, :3], "from_nerf_synthetic")
        R = Rc2w.T
        t = -R @ c2w_cv[:3, 3]
        fx = 0.5 * width / math.tan(0.5 * camera_angle_x)
        if camera_angle_y is not None:
            if not 0 < camera_angle_y < math.pi:
                raise ValueError(f"from_nerf_synthetic: camera_angle_y must be in (0, pi), got {camera_angle_y}")
            fy = 0.5 * height / math.tan(0.5 * camera_angle_y)
        else:
            fy = fx
        return cls(R=R, t=t, fx=fx, fy=fy, cx=0.5 * width, cy=0.5 * height, width=width, height=height, **kw)

    def to_nerf_synthetic(self) -> np.ndarray:
        """(4, 4) Blender/OpenGL camera-to-world matrix (camera looks along its -z)."""
        return self.camera_to_world() @ _GL_TO_CV

    @classmethod
    def from_colmap(
        cls,
        qvec: ArrayLike,
        tvec: ArrayLike,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        **kw: Any,
    ) -> "Camera":
        """From a COLMAP image pose: ``qvec`` = (w, x, y, z) world->camera quaternion (as in
        images.txt), ``tvec`` its translation. COLMAP already uses OpenCV axes and pixel centres
        at integer + 0.5, so the intrinsics carry over unchanged."""
        q = np.asarray(qvec, dtype=np.float64).reshape(-1)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-12:
            raise ValueError(f"from_colmap: qvec must be 4 finite numbers (w, x, y, z), got {qvec!r}")
        R = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()  # scipy wants (x, y, z, w)
        return cls(R=R, t=np.asarray(tvec, dtype=np.float64), fx=fx, fy=fy, cx=cx, cy=cy,
                   width=width, height=height, **kw)

    def to_colmap(self) -> tuple[np.ndarray, np.ndarray]:
        """``(qvec (4,) as (w, x, y, z) with w >= 0, tvec (3,))`` in COLMAP's world->camera form."""
        xyzw = Rotation.from_matrix(self.R).as_quat()
        q = xyzw[[3, 0, 1, 2]]
        if q[0] < 0:  # q and -q are the same rotation; pick COLMAP's usual sign
            q = -q
        return q, self.t.copy()

    @classmethod
    def look_at(
        cls,
        eye: ArrayLike,
        target: ArrayLike,
        up: ArrayLike,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        **kw: Any,
    ) -> "Camera":
        """Camera at ``eye`` looking at ``target``; ``up`` is the world direction that appears
        up in the image (so camera +y, which points down, is roughly ``-up``)."""
        eye = np.asarray(eye, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        up = np.asarray(up, dtype=np.float64)
        z = target - eye
        nz = np.linalg.norm(z)
        if nz < 1e-12:
            raise ValueError("look_at: eye and target coincide")
        z = z / nz
        x = np.cross(z, up)
        nx = np.linalg.norm(x)
        if nx < 1e-9 * max(1.0, np.linalg.norm(up)):
            raise ValueError("look_at: viewing direction is parallel to 'up'; pick another up vector")
        x = x / nx
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        return cls(R=R, t=-R @ eye, fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height, **kw)

    def __repr__(self) -> str:
        c = self.center
        return (
            f"Camera({self.image_name!r}, {self.width}x{self.height}, fx={self.fx:.3f}, fy={self.fy:.3f}, "
            f"cx={self.cx:.3f}, cy={self.cy:.3f}, center=[{c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}])"
        )
