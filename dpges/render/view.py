"""``dpges view MODEL_OR_RUN``: the real-time OpenGL viewer (a GLFW window, :class:`GLRenderer`).

Every frame builds an OpenCV-convention :class:`~dpges.data.camera.Camera` from the camera
controller and draws the model with the real-time DP-GES renderer straight into the window;
an overlay (text drawn with PIL into an RGBA texture, alpha-blended over the frame, refreshed
4 times a second) shows the model, the settings and the GPU frame time.

Controls::

    left drag                orbit around the target (turntable about the scene's up axis)
    right / middle drag      pan (also shift + left drag); the point under the cursor follows it
    scroll wheel             dolly towards / away from the target
    W A S D                  fly forward / left / back / right (shift: 4x faster)
    Q / E                    fly down / up along the scene's up axis
    R                        reset the view to the start camera
    1 2 3                    all / surfels only / Gaussians only
    4 5 6 7                  one peeled layer / transmittance T_K / depth of a layer / layer count
    [ ]                      previous / next layer (1..K) for 4 and 6
    K                        cycle the number of layers K = 1..4
    G                        GES mode on/off (K = 1, w = 255: opaque surfels, one layer)
    B                        white / black background
    H                        hide / show the overlay
    P                        save a screenshot (PNG)
    Esc, Ctrl+Q              quit

The view starts at the first training camera of the run when its dataset is available
(intrinsics fitted to the window, keeping its field of view: :func:`fit_intrinsics`), else on an
orbit camera around the model (:func:`dpges.render.offline.model_orbit`).

Frame time: each pass is timed on the GPU with GL_TIME_ELAPSED queries
(``GLRenderer.draw(timing="deferred")``: read two frames later, so the CPU never waits for the
GPU); the overlay shows the median of the frames since its last
refresh and the per-pass split. A driver without timer queries gets the wall time of
draw + glFinish, and the overlay says so. There is no smoothed frame counter.

Without a display (no X/Wayland) the command says so and suggests ``xvfb-run``; scripted use
(``--frames N --screenshot out.png --keys 2``) works under Xvfb.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import numpy as np

__all__ = ["ViewConfig", "run_view", "OrbitController", "ViewState", "fit_intrinsics", "ViewerError",
           "NO_DISPLAY", "TOGGLE_KEYS"]

NO_DISPLAY = "no display: run under X/Wayland, or `xvfb-run dpges view ...` (apt-get install xvfb)"

TOGGLE_KEYS: dict[str, str] = {
    "1": "all",
    "2": "surfels",
    "3": "gaussians",
    "4": "layer",
    "5": "transmittance",
    "6": "depth",
    "7": "layers",
    "[": "previous layer",
    "]": "next layer",
    "k": "cycle layers K",
    "g": "GES mode",
    "b": "background",
    "r": "reset view",
    "h": "overlay",
    "p": "screenshot",
}
"""The one-press keys (also what ``--keys`` accepts), and what each does."""

_MODE_KEYS = {"1": "all", "2": "surfels", "3": "gaussians", "4": "layer", "5": "transmittance", "6": "depth",
              "7": "layers"}

_HELP_LINES = (
    "1 all  2 surfels  3 Gaussians  4 layer  5 transmittance",
    "6 depth  7 layer count  [ ] layer  K layers  G GES",
    "B background  R reset  H overlay  P screenshot  Esc quit",
    "left drag orbit, right/middle/shift+left pan, wheel dolly",
    "WASD fly, Q/E down/up (shift: faster)",
)


class ViewerError(RuntimeError):
    """The viewer cannot run here (no display, no OpenGL 3.3 window, no glfw); one-line message."""


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# --------------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------------


@dataclass
class ViewConfig:
    """Open the real-time OpenGL viewer on a model (a model.ply or a training run folder).

    Mouse: left drag orbits, right/middle (or shift+left) drag pans, the wheel dollies.
    Keys: W A S D fly, Q/E down/up (shift: faster), R resets the view;
    1 all, 2 surfels, 3 Gaussians, 4 one peeled layer, 5 transmittance map, 6 depth map,
    7 layer count; [ and ] choose the layer (1..K); K cycles the number of layers 1..4;
    G toggles GES mode (K = 1, w = 255); B white/black background; H hides the overlay;
    P saves a screenshot; Esc or Ctrl+Q quits.
    The overlay shows the counts, resolution, mode, K, w and the GPU frame time
    (GL_TIME_ELAPSED per pass). Needs a display: use `xvfb-run dpges view ...` without one."""

    model: Path = field(metadata={"exists": True})
    """model.ply or a training run folder."""
    width: int = 1280
    """Window width in pixels."""
    height: int = 720
    """Window height in pixels."""
    data: Optional[Path] = field(default=None, metadata={"exists": True})
    """Dataset folder for the start camera (default: the one the run was trained on; an orbit
    camera around the model when there is none)."""
    mode: Literal["all", "surfels", "gaussians", "layer", "transmittance", "depth", "layers"] = "all"
    """Initial view mode (keys 1-7)."""
    layer: int = 1
    """Initial layer (1..K) shown by the layer and depth modes."""
    num_layers: Optional[int] = None
    """Initial number of layers K (1..4; default: the model's)."""
    ges: bool = False
    """Start in GES mode (K = 1, w = 255)."""
    background: Literal["model", "white", "black"] = "model"
    """Background: the model's (else the dataset's, else black), white or black."""
    hud: bool = True
    """Show the overlay."""
    vsync: bool = True
    """Wait for the display's refresh between frames."""
    frames: int = 0
    """Frames to render before exiting (0: until the window is closed)."""
    screenshot: Optional[Path] = None
    """Save the window's last frame to this PNG on exit (key P saves NAME_p1.png, ... beside it)."""
    keys: str = ""
    """Toggle keys applied one per frame at the start, e.g. "2" for surfels only, "4]" for layer 2."""

    def validate(self) -> None:
        for name, lo in (("width", 1), ("height", 1), ("frames", 0)):
            v = getattr(self, name)
            if v < lo:
                raise ValueError(f"--{name} must be >= {lo}, got {v}")
        if self.width > 16384 or self.height > 16384:
            raise ValueError(f"--width/--height must be <= 16384, got {self.width}x{self.height}")
        if not 1 <= self.layer <= 4:
            raise ValueError(f"--layer must be 1..4, got {self.layer}")
        if self.num_layers is not None and not 1 <= self.num_layers <= 4:
            raise ValueError(f"--num-layers must be 1..4, got {self.num_layers}")
        bad = sorted({c for c in self.keys.lower() if not c.isspace() and c not in TOGGLE_KEYS})
        if bad:
            raise ValueError(f"--keys: unknown key(s) {''.join(bad)!r}; use {''.join(TOGGLE_KEYS)}")
        n = len(_script(self.keys))
        if self.frames and self.frames < n:
            raise ValueError(f"--frames {self.frames} is fewer than the {n} scripted keys (one is applied per frame)")
        if self.screenshot is not None and Path(self.screenshot).suffix.lower() != ".png":
            raise ValueError(f"--screenshot {self.screenshot}: the screenshot is a PNG; name it *.png")


def _script(keys: str) -> list[str]:
    return [c for c in keys.lower() if not c.isspace()]


# --------------------------------------------------------------------------------------------
# camera controller (pure numpy, no GL)
# --------------------------------------------------------------------------------------------


def fit_intrinsics(fx: float, fy: float, cx: float, cy: float, width0: int, height0: int,
                   width: int, height: int) -> tuple[float, float, float, float]:
    """Intrinsics of a ``width0 x height0`` camera for a ``width x height`` window, keeping its
    field of view whole and its pixels' aspect: with ``s = min(width / width0, height / height0)``,

        fx' = s fx,  fy' = s fy,  cx' = width / 2 + s (cx - width0 / 2),  cy' = height / 2 + s (cy - height0 / 2)

    so the original image fits the window (centred, principal-point offset kept) and a window of
    another aspect shows more on one axis, never a stretched picture."""
    s = min(width / width0, height / height0)
    return fx * s, fy * s, 0.5 * width + s * (cx - 0.5 * width0), 0.5 * height + s * (cy - 0.5 * height0)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: the rotation by ``angle`` (right-handed) about the unit ``axis``,
    ``Q = I + sin(a) [k]x + (1 - cos(a)) [k]x^2``."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    out = U @ Vt
    if np.linalg.det(out) < 0:
        out[2] *= -1
    return out


class OrbitController:
    """An orbit / pan / dolly / fly camera in OpenCV convention (no GL: unit-testable).

    State: the world->camera rotation ``R`` (rows: camera +x right, +y down, +z forward, in
    world coordinates), the ``target`` the camera orbits and the ``distance`` to it; so

        eye = target - distance R[2],    x_cam = R (x_world - eye),    t = -R eye.

    * orbit (turntable, "grab the model"): ``Q = Rot(up, -k dx) Rot(R[0], -k dy)`` about the
      target, ``R' = R Q^T``, eye' = target - distance R'[2]; the distance is unchanged and the
      pitch stops 3 degrees short of the up axis;
    * pan: target and eye move by ``-(dx R[0] + dy R[1]) distance / fy``, so a point at the
      target's depth stays under the cursor;
    * dolly: ``distance *= 0.85^steps`` (wheel up = closer), at least ``1e-3 radius``;
    * fly: target and eye move by ``speed dt (f R[2] + r R[0] + u up)``, speed = the scene radius
      per second.

    ``up`` is the scene's up axis (world), used by orbit and by Q/E.
    """

    ORBIT_RAD_PER_PX = 0.005
    DOLLY_BASE = 0.85
    MIN_PITCH_DEG = 3.0

    def __init__(self, R: np.ndarray, eye: np.ndarray, target: np.ndarray, up: np.ndarray, *, radius: float,
                 intrinsics: tuple[float, float, float, float], size: tuple[int, int]):
        R = _orthonormal(np.asarray(R, dtype=np.float64))
        eye = np.asarray(eye, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        up = np.asarray(up, dtype=np.float64)
        if not np.linalg.norm(up) > 0:
            raise ValueError("OrbitController: up must be a non-zero vector")
        self.up = up / np.linalg.norm(up)
        self.radius = max(float(radius), 1e-6)
        self.base_intrinsics = tuple(float(v) for v in intrinsics)
        self.base_size = (int(size[0]), int(size[1]))
        self.width, self.height = self.base_size
        d = float(np.dot(target - eye, R[2]))
        if not d > 0:
            d = self.radius
        self.R = R
        self.distance = d
        self.target = eye + d * R[2]  # on the optical axis, so the start image is exactly the given camera's
        self._home = (self.R.copy(), self.target.copy(), self.distance)

    # ---- construction ----------------------------------------------------------------------
    @classmethod
    def from_camera(cls, camera, pivot: np.ndarray, up: np.ndarray, radius: float) -> "OrbitController":
        """Start at ``camera`` (pose and intrinsics) orbiting the point of its optical axis nearest
        ``pivot`` (``target = C + ((pivot - C) . R[2]) R[2]``; ``radius`` ahead when that is behind it)."""
        eye = camera.center
        depth = float(np.dot(np.asarray(pivot, dtype=np.float64) - eye, camera.R[2]))
        if not depth > 1e-3 * radius:
            depth = radius
        return cls(camera.R, eye, eye + depth * camera.R[2], up, radius=radius,
                   intrinsics=(camera.fx, camera.fy, camera.cx, camera.cy), size=(camera.width, camera.height))

    # ---- pose ------------------------------------------------------------------------------
    @property
    def eye(self) -> np.ndarray:
        return self.target - self.distance * self.R[2]

    def resize(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) for the current size (:func:`fit_intrinsics` of the start camera's)."""
        return fit_intrinsics(*self.base_intrinsics, *self.base_size, self.width, self.height)

    def camera(self, background=(0.0, 0.0, 0.0)):
        """The :class:`~dpges.data.camera.Camera` of the current pose and window size."""
        from dpges.data.camera import Camera

        fx, fy, cx, cy = self.intrinsics()
        return Camera(R=self.R.copy(), t=-self.R @ self.eye, fx=fx, fy=fy, cx=cx, cy=cy, width=self.width,
                      height=self.height, background=tuple(background), image_name="view")

    # ---- motions ---------------------------------------------------------------------------
    def orbit(self, dx: float, dy: float) -> None:
        """Turntable orbit for a drag of (dx, dy) pixels (see the class docstring)."""
        k = self.ORBIT_RAD_PER_PX
        yaw = _rotation(self.up, -k * dx)
        R = self.R @ yaw.T
        pitched = R @ _rotation(R[0], -k * dy).T
        limit = math.cos(math.radians(self.MIN_PITCH_DEG))
        if abs(float(np.dot(pitched[2], self.up))) < limit:
            R = pitched
        self.R = _orthonormal(R)

    def pan(self, dx: float, dy: float) -> None:
        """Move eye and target together so the target-depth point follows a (dx, dy) pixel drag."""
        fy = self.intrinsics()[1]
        step = self.distance / fy
        self.target = self.target - step * (dx * self.R[0] + dy * self.R[1])

    def dolly(self, steps: float) -> None:
        """Scroll ``steps`` notches: ``distance *= 0.85^steps`` (positive = towards the target)."""
        self.distance = max(self.distance * self.DOLLY_BASE ** float(steps), 1e-3 * self.radius)

    def fly(self, forward: float, right: float, up: float, dt: float) -> None:
        """Translate eye and target by ``radius dt (forward R[2] + right R[0] + up up)`` (each in -1..1)."""
        v = forward * self.R[2] + right * self.R[0] + up * self.up
        self.target = self.target + self.radius * float(dt) * v

    def reset(self) -> None:
        R, target, distance = self._home
        self.R, self.target, self.distance = R.copy(), target.copy(), distance


# --------------------------------------------------------------------------------------------
# toggles (pure)
# --------------------------------------------------------------------------------------------


@dataclass
class ViewState:
    """What the frame shows; :meth:`press` applies one toggle key."""

    mode: str = "all"
    layer: int = 1
    """1-based layer of the layer/depth modes (<= K)."""
    num_layers: int = 3
    rim_weight: float = 30.0
    ges: bool = False
    background: tuple = (0.0, 0.0, 0.0)
    hud: bool = True

    @property
    def K(self) -> int:
        """Layers drawn: 1 in GES mode, else num_layers."""
        return 1 if self.ges else self.num_layers

    @property
    def w(self) -> float:
        from dpges.kernels.constants import GES_RIM_WEIGHT

        return GES_RIM_WEIGHT if self.ges else self.rim_weight

    def press(self, key: str) -> str | None:
        """Apply toggle ``key`` (see :data:`TOGGLE_KEYS`); returns the action for keys the caller
        handles ("reset view", "screenshot"), the toggle's name otherwise, None if unknown."""
        key = key.lower()
        if key in _MODE_KEYS:
            self.mode = _MODE_KEYS[key]
        elif key == "[":
            self.layer = max(1, self.layer - 1)
        elif key == "]":
            self.layer = min(self.K, self.layer + 1)
        elif key == "k":  # cycles the layers drawn, 1 -> 2 -> 3 -> 4 -> 1; leaves GES mode
            self.num_layers = self.K % 4 + 1
            self.ges = False
        elif key == "g":
            self.ges = not self.ges
        elif key == "b":
            self.background = (0.0, 0.0, 0.0) if min(self.background) >= 0.999 else (1.0, 1.0, 1.0)
        elif key == "h":
            self.hud = not self.hud
        elif key not in TOGGLE_KEYS:
            return None
        self.layer = min(max(self.layer, 1), self.K)
        return TOGGLE_KEYS[key]

    def describe(self) -> str:
        mode = self.mode + (f" {self.layer}/{self.K}" if self.mode in ("layer", "depth") else "")
        bg = {(0.0, 0.0, 0.0): "black", (1.0, 1.0, 1.0): "white"}.get(tuple(float(c) for c in self.background),
                                                                      "(%.2g, %.2g, %.2g)" % tuple(self.background))
        return f"mode {mode}   K={self.K}  w={self.w:g}{'  GES mode' if self.ges else ''}   background {bg}"


# --------------------------------------------------------------------------------------------
# frame timing
# --------------------------------------------------------------------------------------------


class _Timings:
    """GPU pass times of the frames since the last overlay refresh (or wall times when the
    driver has no timer queries)."""

    def __init__(self):
        self.gpu: list[tuple[float, float, float, float]] = []
        self.wall: list[float] = []
        self.all_totals: list[float] = []
        self.gpu_timer = True

    def add(self, timing, wall_ms: float | None) -> None:
        if timing is not None and timing.total_ms is not None:
            parts = (timing.peel_ms, timing.blend_ms, timing.gaussian_ms, timing.display_ms)
            self.gpu.append(parts)
            self.all_totals.append(sum(parts))
        else:
            self.gpu_timer = False
            if wall_ms is not None:
                self.wall.append(wall_ms)
                self.all_totals.append(wall_ms)

    def summary(self) -> tuple[str, float | None]:
        """(overlay line, median frame ms) of the collected frames; clears them."""
        if self.gpu:
            a = np.asarray(self.gpu)
            i = int(np.argsort(a.sum(1))[len(a) // 2])  # the median frame, with its own split
            p, b, g, d = a[i]
            total = float(a[i].sum())
            line = (f"GPU {total:.2f} ms/frame (GL_TIME_ELAPSED, median of {len(a)})\n"
                    f"  peel {p:.2f}  blend {b:.2f}  Gaussians {g:.2f}  display {d:.2f}")
        elif self.wall:
            total = float(np.median(self.wall))
            line = (f"no GPU timer queries on this driver; wall time of\n"
                    f"  draw + glFinish {total:.2f} ms/frame (median of {len(self.wall)})")
        else:
            return ("GPU frame time: measuring...\n", None)
        self.gpu.clear()
        self.wall.clear()
        return line, total


# --------------------------------------------------------------------------------------------
# overlay
# --------------------------------------------------------------------------------------------

_HUD_VS = """#version 330 core
uniform vec4 u_rect;    // x, y (from the window's top-left), width, height in pixels
uniform vec2 u_screen;  // window size in pixels
out vec2 v_uv;
void main() {
    vec2 c = vec2(float(gl_VertexID & 1), float(gl_VertexID >> 1));  // strip (0,0) (1,0) (0,1) (1,1)
    vec2 p = u_rect.xy + c * u_rect.zw;
    v_uv = c;  // texture row 0 = the text image's top row
    gl_Position = vec4(2.0 * p.x / u_screen.x - 1.0, 1.0 - 2.0 * p.y / u_screen.y, 0.0, 1.0);
}
"""

_HUD_FS = """#version 330 core
uniform sampler2D u_tex;
in vec2 v_uv;
out vec4 o_col;
void main() { o_col = texture(u_tex, v_uv); }
"""


def _font(size: int):
    from PIL import ImageFont

    for name in ("DejaVuSansMono.ttf", "LiberationMono-Regular.ttf", "DejaVuSans.ttf"):
        try:
            return ImageFont.truetype(name, size)
        except OSError:
            continue
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


class _Overlay:
    """Text lines drawn with PIL into an RGBA texture, drawn as an alpha-blended quad at the
    window's top-left corner (white text on a translucent black panel)."""

    PAD = 6

    def __init__(self, ctx):
        self.ctx = ctx
        self.fonts: dict = {}
        self.prog = ctx.program(vertex_shader=_HUD_VS, fragment_shader=_HUD_FS)
        self.vao = ctx.vertex_array(self.prog, [])
        self.tex = None
        self.lines: tuple = ()

    def set_text(self, lines: list[str], font_size: int = 13) -> None:
        from PIL import Image, ImageDraw

        key = (tuple(lines), font_size)
        if key == self.lines and self.tex is not None:
            return
        self.lines = key
        if font_size not in self.fonts:
            self.fonts[font_size] = _font(font_size)
        font = self.fonts[font_size]
        probe = ImageDraw.Draw(Image.new("RGBA", (1, 1)))
        boxes = [probe.textbbox((0, 0), ln or " ", font=font) for ln in lines]
        line_h = max(b[3] for b in boxes) + 3
        w = max(b[2] for b in boxes) + 2 * self.PAD
        h = line_h * len(lines) + 2 * self.PAD
        img = Image.new("RGBA", (w, h), (0, 0, 0, 150))
        draw = ImageDraw.Draw(img)
        for i, ln in enumerate(lines):
            draw.text((self.PAD, self.PAD + i * line_h), ln, font=font, fill=(255, 255, 255, 255))
        if self.tex is None or self.tex.size != img.size:
            if self.tex is not None:
                self.tex.release()
            self.tex = self.ctx.texture(img.size, 4, data=img.tobytes())
            self.tex.filter = (0x2600, 0x2600)  # GL_NEAREST: one texel per pixel
        else:
            self.tex.write(img.tobytes())

    def draw(self, screen, width: int, height: int) -> None:
        import moderngl

        if self.tex is None:
            return
        ctx = self.ctx
        screen.use()
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        ctx.blend_equation = moderngl.FUNC_ADD
        self.tex.use(0)
        self.prog["u_tex"].value = 0
        tw, th = self.tex.size
        self.prog["u_rect"].value = (0.0, 0.0, float(tw), float(th))
        self.prog["u_screen"].value = (float(width), float(height))
        self.vao.render(moderngl.TRIANGLE_STRIP, vertices=4)
        ctx.disable(moderngl.BLEND)

    def release(self) -> None:
        for obj in (self.tex, self.vao, self.prog):
            if obj is not None:
                obj.release()


# --------------------------------------------------------------------------------------------
# start camera
# --------------------------------------------------------------------------------------------


def start_view(opened, cfg: ViewConfig) -> tuple[OrbitController, tuple | None, str]:
    """(controller, dataset background or None, where the start camera came from)."""
    from dpges.data.dataset import DatasetError

    from .model import mean_up
    from .offline import model_bounds, model_orbit

    centre, radius = model_bounds(opened.model)
    radius = max(radius, 1e-3)
    run_cfg = opened.run_config or {}
    data_path = cfg.data or run_cfg.get("data")
    data, note = None, ""
    if data_path is not None:
        if cfg.data is None and not Path(data_path).exists():
            note = f" (the run's dataset {data_path} is not there)"
        else:
            try:
                data = opened.dataset(data_path)
            except (DatasetError, OSError) as exc:
                if cfg.data is not None:
                    raise
                note = f" (the run's dataset could not be read: {_one_line(exc)})"
    if data is not None and data.train:
        cams = [v.camera for v in data.train]
        ctrl = OrbitController.from_camera(cams[0], centre, mean_up(cams), radius)
        return ctrl, tuple(data.background), f"training camera {data.train[0].name} of {data_path}"
    cam = model_orbit(centre, radius, 1, cfg.width, cfg.height)[0]
    ctrl = OrbitController.from_camera(cam, centre, np.array([0.0, 0.0, 1.0]), radius)
    return ctrl, None, "an orbit camera around the model" + note


# --------------------------------------------------------------------------------------------
# window
# --------------------------------------------------------------------------------------------


class _Window:
    """A GLFW window with an OpenGL 3.3 core (forward-compatible) context and its moderngl context."""

    def __init__(self, width: int, height: int, title: str, vsync: bool):
        try:
            import glfw
        except ImportError as exc:  # the package, or the libglfw it bundles
            raise ViewerError(f"the viewer needs the glfw package (pip install 'glfw>=2.7'): {_one_line(exc)}") from None
        self.glfw = glfw
        self.errors: list[str] = []

        def on_error(code, description):
            text = description.decode(errors="replace") if isinstance(description, bytes) else str(description)
            self.errors.append(text)

        self._on_error = on_error
        glfw.set_error_callback(on_error)
        if not glfw.init():
            raise ViewerError(f"{NO_DISPLAY} (GLFW: {self._last_error()})")
        self.alive = True
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        glfw.window_hint(glfw.DOUBLEBUFFER, True)
        glfw.window_hint(glfw.DEPTH_BITS, 0)
        self.win = glfw.create_window(width, height, title, None, None)
        if not self.win:
            err = self._last_error()
            self.close()
            raise ViewerError(f"{NO_DISPLAY}; no OpenGL 3.3 core window could be opened (GLFW: {err})")
        glfw.make_context_current(self.win)
        glfw.swap_interval(1 if vsync else 0)
        try:
            import moderngl

            self.ctx = moderngl.create_context(require=330)
        except Exception as exc:
            self.close()
            raise ViewerError(f"the window's OpenGL context is not usable by moderngl: {_one_line(exc)}") from None

    def _last_error(self) -> str:
        return self.errors[-1] if self.errors else "unknown error"

    def framebuffer_size(self) -> tuple[int, int]:
        return tuple(self.glfw.get_framebuffer_size(self.win))

    def window_size(self) -> tuple[int, int]:
        return tuple(self.glfw.get_window_size(self.win))

    def close(self) -> None:
        if getattr(self, "alive", False):
            self.alive = False
            if getattr(self, "win", None):
                self.glfw.destroy_window(self.win)
                self.win = None
            self.glfw.terminate()


def read_screen(ctx, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 of the window's back buffer, row 0 at the top (glReadPixels is bottom-up)."""
    raw = ctx.screen.read(viewport=(0, 0, width, height), components=3, alignment=1)
    return np.frombuffer(raw, dtype=np.uint8).reshape(height, width, 3)[::-1].copy()


def save_screenshot(path: Path, rgb: np.ndarray) -> Path:
    import io

    from PIL import Image

    from dpges.atomic import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
    return path


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------


def run_view(cfg: ViewConfig) -> int:
    from .model import open_model

    cfg.validate()
    opened = open_model(cfg.model)
    opened.require_dpges("the OpenGL viewer")
    ctrl, data_bg, start_from = start_view(opened, cfg)
    settings = opened.settings
    bg = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}.get(cfg.background)
    if bg is None:
        bg = settings.background or data_bg or (0.0, 0.0, 0.0)
    state = ViewState(mode=cfg.mode, layer=cfg.layer, num_layers=int(cfg.num_layers or settings.num_layers),
                      rim_weight=float(settings.rim_weight), ges=cfg.ges, background=tuple(float(c) for c in bg),
                      hud=cfg.hud)
    state.layer = min(state.layer, state.K)
    print(opened.describe())
    print(f"start: {start_from}")

    from dpges.gl.context import prepare_for_gl

    prepare_for_gl()  # before Mesa's LLVM is loaded (dpges.gl.context)
    window = _Window(cfg.width, cfg.height, f"dpges view: {opened.path.name}", cfg.vsync)
    try:
        return _loop(cfg, opened, window, ctrl, state)
    except ViewerError:
        raise
    except Exception as exc:
        import moderngl

        if isinstance(exc, (moderngl.Error, window.glfw.GLFWError)):
            raise ViewerError(f"OpenGL/GLFW failure in the viewer: {_one_line(exc)}") from None
        raise
    finally:
        window.close()


class _Input:
    """Mouse and keyboard state fed by GLFW callbacks into the controller and the toggles."""

    def __init__(self, window: _Window, ctrl: OrbitController, state: ViewState):
        glfw = window.glfw
        self.glfw, self.win, self.ctrl, self.state = glfw, window.win, ctrl, state
        self.drag: str | None = None
        self.last: tuple[float, float] | None = None
        self.pending: list[str] = []  # actions for the loop: reset view, screenshot
        self.changed = True  # a toggle changed what the overlay and the title say
        self._key_chars = {getattr(glfw, f"KEY_{c}"): c for c in "1234567"}
        self._key_chars.update({getattr(glfw, f"KEY_KP_{c}"): c for c in "1234567"})
        self._key_chars.update({glfw.KEY_LEFT_BRACKET: "[", glfw.KEY_RIGHT_BRACKET: "]", glfw.KEY_K: "k",
                                glfw.KEY_G: "g", glfw.KEY_B: "b", glfw.KEY_R: "r", glfw.KEY_H: "h", glfw.KEY_P: "p"})
        glfw.set_key_callback(self.win, self.on_key)
        glfw.set_mouse_button_callback(self.win, self.on_button)
        glfw.set_cursor_pos_callback(self.win, self.on_cursor)
        glfw.set_scroll_callback(self.win, self.on_scroll)

    def press(self, ch: str) -> None:
        action = self.state.press(ch)
        if action in ("reset view", "screenshot"):
            self.pending.append(action)
        self.changed = True

    def on_key(self, win, key, scancode, action, mods):
        glfw = self.glfw
        if action != glfw.PRESS:
            return
        if key == glfw.KEY_ESCAPE or (key == glfw.KEY_Q and mods & glfw.MOD_CONTROL):
            glfw.set_window_should_close(win, True)
        elif key in self._key_chars and not mods & glfw.MOD_CONTROL:
            self.press(self._key_chars[key])

    def _scale(self) -> float:
        """Framebuffer pixels per window unit (HiDPI)."""
        fw, _ = self.glfw.get_framebuffer_size(self.win)
        ww, _ = self.glfw.get_window_size(self.win)
        return fw / ww if ww else 1.0

    def on_button(self, win, button, action, mods):
        glfw = self.glfw
        if action == glfw.PRESS:
            if button == glfw.MOUSE_BUTTON_LEFT:
                self.drag = "pan" if mods & glfw.MOD_SHIFT else "orbit"
            elif button in (glfw.MOUSE_BUTTON_RIGHT, glfw.MOUSE_BUTTON_MIDDLE):
                self.drag = "pan"
            self.last = glfw.get_cursor_pos(win)
        elif action == glfw.RELEASE:
            self.drag = None

    def on_cursor(self, win, x, y):
        if self.drag is not None and self.last is not None:
            dx, dy = x - self.last[0], y - self.last[1]
            if self.drag == "orbit":
                self.ctrl.orbit(dx, dy)
            else:
                s = self._scale()
                self.ctrl.pan(dx * s, dy * s)
        self.last = (x, y)

    def on_scroll(self, win, xoff, yoff):
        self.ctrl.dolly(yoff)

    def fly(self, dt: float) -> None:
        glfw, win = self.glfw, self.win
        if glfw.get_key(win, glfw.KEY_LEFT_CONTROL) or glfw.get_key(win, glfw.KEY_RIGHT_CONTROL):
            return
        k = lambda key: 1.0 if glfw.get_key(win, key) == glfw.PRESS else 0.0  # noqa: E731
        f, r, u = k(glfw.KEY_W) - k(glfw.KEY_S), k(glfw.KEY_D) - k(glfw.KEY_A), k(glfw.KEY_E) - k(glfw.KEY_Q)
        if f or r or u:
            fast = 4.0 if (k(glfw.KEY_LEFT_SHIFT) or k(glfw.KEY_RIGHT_SHIFT)) else 1.0
            self.ctrl.fly(f * fast, r * fast, u * fast, min(dt, 0.1))


def _shot_path(cfg: ViewConfig, n: int) -> Path:
    """Where key P saves screenshot ``n``: beside --screenshot (NAME_pN.png), else in the current folder."""
    if cfg.screenshot is not None:
        p = Path(cfg.screenshot)
        return p.with_name(f"{p.stem}_p{n}{p.suffix}")
    return Path(time.strftime("dpges_view_%Y%m%d_%H%M%S") + f"_{n}.png")


def _loop(cfg: ViewConfig, opened, window: _Window, ctrl: OrbitController, state: ViewState) -> int:
    from .gl import GLRenderer, gl_info

    glfw, ctx = window.glfw, window.ctx
    info = gl_info(ctx)
    print(f"OpenGL: {info['renderer']} ({info['version']}, {info['vendor']})")
    renderer = GLRenderer(opened.model, opened.settings, ctx=ctx)
    overlay = _Overlay(ctx)
    inp = _Input(window, ctrl, state)
    script = _script(cfg.keys)
    timings = _Timings()
    gpu_timer = renderer.has_timer_queries
    model = opened.model
    path = Path(opened.path).resolve()
    name = path.parent.name if path.name == "model.ply" and path.parent.name else path.name
    frame = 0
    last_t = time.perf_counter()
    last_hud = -math.inf
    time_line, median_ms = "GPU frame time: measuring...\n", None
    shots = 0
    try:
        while True:
            glfw.poll_events()
            closing = bool(glfw.window_should_close(window.win))  # draw this last frame, then stop
            if frame < len(script):
                inp.press(script[frame])
            now = time.perf_counter()
            inp.fly(now - last_t)
            last_t = now
            if "reset view" in inp.pending:
                ctrl.reset()
            fw, fh = window.framebuffer_size()
            if fw <= 0 or fh <= 0:  # minimised
                if closing:
                    break
                inp.pending.clear()
                glfw.wait_events_timeout(0.1)
                continue
            if (fw, fh) != (ctrl.width, ctrl.height):
                ctrl.resize(fw, fh)
                inp.changed = True
            ctx.screen.viewport = (0, 0, fw, fh)
            cam = ctrl.camera(state.background)
            t0 = time.perf_counter()
            renderer.draw(cam, num_layers=state.K, rim_weight=state.w, mode=state.mode, layer=state.layer - 1,
                          background=state.background, screen=ctx.screen,
                          timing="deferred" if gpu_timer else True)  # deferred: no CPU-GPU stall
            wall_ms = None
            if not gpu_timer:  # no timer queries
                ctx.finish()
                wall_ms = (time.perf_counter() - t0) * 1e3
            timings.add(renderer.timing, wall_ms)
            refresh = now - last_hud >= 0.25
            if refresh:
                line, ms = timings.summary()
                if ms is not None:
                    time_line, median_ms = line, ms
                last_hud = now
            if refresh or inp.changed:
                overlay.set_text([f"{name}: {model.num_surfels} surfels + {model.num_gaussians} Gaussians, {fw}x{fh}",
                                  state.describe(), *time_line.split("\n"), f"GL: {info['renderer']}",
                                  *_HELP_LINES], font_size=13 if fw >= 560 else 10)
                unit = "GPU" if timings.gpu_timer else "wall"
                ms_text = f", {median_ms:.1f} ms {unit}" if median_ms is not None else ""
                glfw.set_window_title(window.win, f"dpges view: {name}: {state.mode}, K={state.K}, w={state.w:g}, "
                                                  f"{fw}x{fh}{ms_text}")
                inp.changed = False
            if state.hud:
                overlay.draw(ctx.screen, fw, fh)
            last_frame = closing or (bool(cfg.frames) and frame + 1 >= cfg.frames)
            if last_frame and cfg.screenshot is not None:
                print(f"screenshot: {save_screenshot(cfg.screenshot, read_screen(ctx, fw, fh))}")
            if "screenshot" in inp.pending:
                shots += 1
                print(f"screenshot: {save_screenshot(_shot_path(cfg, shots), read_screen(ctx, fw, fh))}")
            inp.pending.clear()
            glfw.swap_buffers(window.win)
            frame += 1
            if last_frame:
                break
    finally:
        overlay.release()
        renderer.release()
    totals = timings.all_totals
    if totals:
        kind = "GPU (GL_TIME_ELAPSED)" if timings.gpu_timer else "wall (draw + glFinish)"
        print(f"{frame} frame(s) at {ctrl.width}x{ctrl.height}; median {kind} frame time "
              f"{float(np.median(totals)):.2f} ms")
    return 0
