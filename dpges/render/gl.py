"""The real-time DP-GES renderer on the programmable graphics pipeline (moderngl; vertex and
fragment shaders only, no compute, no sorting). docs/METHOD.md, "Real-time renderer".

One frame, for a camera and K layers:

1. peel pass k = 1..K: surfels as instanced quads; each fragment is the exact ray-plane
   intersection at the pixel centre; layer k keeps the fragment that follows layer k-1 in the
   lexicographic (depth key, surfel id) order (``peel.frag``);
2. blend pass: C_s, the packed (D~_1, D~_2, T_1, T_2) texture, and the culling depth d_cull
   into the depth buffer (``blend.frag``);
3. Gaussian pass: instanced screen quads, depth test on, depth write off, additive float
   blending of (t_s a c, t_s a) (``gaussian.frag``);
4. display: C = (C_s + C_G) / (1 + W_G) (``display.frag``).

The model is uploaded once (:mod:`dpges.scene.pack`); a camera change only sets uniforms.
Render targets are made per image size and kept.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dpges.scene.pack import PackedSet, pack_gaussians, pack_surfels
from dpges.scene.params import Model
from dpges.scene.settings import RenderSettings

from .glsl import program_source

__all__ = ["GLRenderer", "GLError", "FrameTiming", "VIEW_MODES", "gl_info"]

VIEW_MODES = ("all", "surfels", "gaussians", "layer", "transmittance", "depth", "layers")
"""What a frame shows: the model; the surfel composite alone; the Gaussians alone (no surfel
layers); one peeled layer over the background; the transmittance T_K behind the K layers;
the depth of one layer; the number of layers per pixel."""

_DISPLAY_MODE = {"all": 0, "surfels": 0, "gaussians": 0, "layer": 1, "transmittance": 2, "depth": 3, "layers": 4}


def _timing(queries) -> "FrameTiming":
    """Pass times from four GL_TIME_ELAPSED queries. moderngl reads them as 32-bit nanoseconds:
    a pass over 4.295 s saturates at 2^32 - 1 and is reported as None (unknown), not 4295 ms."""
    return FrameTiming(*[None if q.elapsed >= 0xFFFFFFFF else q.elapsed / 1e6 for q in queries])


class GLError(RuntimeError):
    """No usable OpenGL context, or a shader/driver failure; the message says what to install."""


@dataclass
class FrameTiming:
    """GPU time of one frame's passes (GL_TIME_ELAPSED), in milliseconds; None where the driver
    has no timer queries."""

    peel_ms: float | None
    blend_ms: float | None
    gaussian_ms: float | None
    display_ms: float | None

    @property
    def total_ms(self) -> float | None:
        parts = (self.peel_ms, self.blend_ms, self.gaussian_ms, self.display_ms)
        return None if any(p is None for p in parts) else sum(parts)


def gl_info(ctx) -> dict:
    """Vendor / renderer / version strings of a context (reported with every benchmark number)."""
    i = ctx.info
    return {"vendor": i.get("GL_VENDOR"), "renderer": i.get("GL_RENDERER"), "version": i.get("GL_VERSION")}


def create_context(require: int = 330):
    """A headless context (EGL), or a GLError naming the system packages to install."""
    from dpges.gl.context import create_headless_context

    try:
        return create_headless_context(require=require)
    except Exception as exc:  # moderngl/glcontext raise plain Exceptions
        raise GLError(
            f"no OpenGL {require // 100}.{require % 100 // 10} context could be created through EGL ({exc}). "
            "Install the Mesa EGL/GL drivers: `sudo apt-get install -y --no-install-recommends libegl1 libgl1 "
            "libgl1-mesa-dri` (Debian/Ubuntu), or run on a machine with a GPU driver") from None


def bounding_sphere(surfels: PackedSet, gaussians: PackedSet) -> tuple[np.ndarray, float]:
    """Centre and radius enclosing every primitive centre plus 4x its largest extent (packed rows:
    surfel tangent axes, Gaussian scales), for the depth key's far plane."""
    pts = [p.data[:, :3] for p in (surfels, gaussians) if p.count]
    if not pts:
        return np.zeros(3), 1.0
    pts = np.concatenate(pts, 0).astype(np.float64)
    lo, hi = pts.min(0), pts.max(0)
    reach = 0.0
    if surfels.count:
        reach = max(reach, float(np.linalg.norm(surfels.data[:, 4:7], axis=1).max()),
                    float(np.linalg.norm(surfels.data[:, 8:11], axis=1).max()))
    if gaussians.count:
        reach = max(reach, float(np.abs(gaussians.data[:, 8:11]).max()))
    return 0.5 * (lo + hi), float(np.linalg.norm(hi - lo) * 0.5 + 4.0 * reach)


class _Targets:
    """Render targets of one image size; layer k's textures are made when a frame first uses it
    (a layer costs 24 bytes a pixel)."""

    def __init__(self, ctx, width: int, height: int):
        size = (width, height)
        self.ctx, self.size = ctx, size
        self.depth = ctx.depth_texture(size)
        self.col: list = []
        self.key: list = []
        self.peel: list = []
        self.acc = ctx.texture(size, 4, dtype="f4")
        self.dt = ctx.texture(size, 4, dtype="f4")
        self.dt2 = ctx.texture(size, 4, dtype="f4")
        self.out = ctx.texture(size, 4, dtype="f4")
        for t in (self.acc, self.dt, self.dt2, self.out):
            t.filter = (0x2600, 0x2600)  # GL_NEAREST: every read is a texelFetch anyway
        # the blend pass writes only what the frame reads: DT for K >= 2, DT2 for K = 4 and two views
        self.blend = {(False, False): ctx.framebuffer([self.acc], self.depth),
                      (True, False): ctx.framebuffer([self.acc, self.dt], self.depth),
                      (True, True): ctx.framebuffer([self.acc, self.dt, self.dt2], self.depth)}
        self.gauss = ctx.framebuffer([self.acc], self.depth)
        self.final = ctx.framebuffer([self.out])

    def layers(self, K: int) -> None:
        while len(self.col) < K:
            col, key = self.ctx.texture(self.size, 4, dtype="f2"), self.ctx.texture(self.size, 4, dtype="f4")
            col.filter = key.filter = (0x2600, 0x2600)
            self.col.append(col)
            self.key.append(key)
            self.peel.append(self.ctx.framebuffer([col, key], self.depth))

    def release(self) -> None:
        for obj in (*self.peel, *self.blend.values(), self.gauss, self.final, self.depth, *self.col, *self.key, self.acc,
                    self.dt, self.dt2, self.out):
            obj.release()


class GLRenderer:
    """DP-GES in OpenGL for one model.

    Args:
        model: the primitives (rows with NaN/inf must have been dropped: ``load_ply_skipping_nonfinite``).
        settings: layers, w, near, ... (``model.settings`` when None, else the defaults).
        ctx: a moderngl context (default: a new headless EGL one).
    """

    def __init__(self, model: Model | None, settings: RenderSettings | None = None, ctx=None, *,
                 packed: tuple[PackedSet, PackedSet] | None = None):
        import moderngl

        self.mgl = moderngl
        if packed is None:
            packed = (pack_surfels(model.surfels), pack_gaussians(model.gaussians))
        self.settings = (settings or (model.settings if model is not None else None) or RenderSettings()).validate()
        if self.settings.kind != "dpges":
            raise GLError(f"the OpenGL renderer draws DP-GES models; this is a {self.settings.kind} baseline model "
                          "(sorted splatting): render it with `dpges render` or `dpges eval` (offline renderer)")
        self._owns_ctx = ctx is None
        self.ctx = ctx if ctx is not None else create_context()
        self.surfels, self.gaussians = packed
        self._bounds = bounding_sphere(self.surfels, self.gaussians)
        self._max_eps = float(self.surfels.data[:, 3].max()) if self.surfels.count else 0.0
        self._buffers = {name: self.ctx.buffer(p.data.tobytes() if p.count else b"\0" * 16)
                         for name, p in (("surfels", self.surfels), ("gaussians", self.gaussians))}
        self._programs: dict = {}
        self._vaos: dict = {}
        self._targets: _Targets | None = None
        self._queries = None
        self._pending: list = []  # deferred query sets not read yet, oldest first
        self.timing: FrameTiming | None = None

    # ---- set-up -----------------------------------------------------------------------------
    def _constants(self) -> dict[str, float]:
        s = self.settings
        return {"DP_CUTOFF": s.cutoff, "DP_MIP_FILTER": s.mip, "DP_FRUSTUM_CLAMP": s.clamp}

    def _program(self, name: str, num_layers: int, **extra):
        packed = self.gaussians if name == "gaussian" else self.surfels
        defines = {"DP_SH_VEC4": packed.n_sh_vec4, "DP_SB_LOBES": packed.sb_lobes, "DP_NCOL": packed.vec4s - 3}
        if name != "peel":  # the peel program is the same for every K
            defines["DP_NUM_LAYERS"] = num_layers
        defines.update(extra)
        key = (name, tuple(sorted(defines.items())))
        if key not in self._programs:
            vs, fs = program_source(name, "gl330", defines, self._constants())
            try:
                self._programs[key] = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
            except Exception as exc:
                raise GLError(f"the {name} shader did not compile or link on "
                              f"{gl_info(self.ctx)['renderer']}: {exc}") from None
        return self._programs[key]

    def _vao(self, name: str, num_layers: int, **extra):
        prog = self._program(name, num_layers, **extra)
        key = id(prog)
        if key not in self._vaos:
            if name in ("peel", "gaussian"):
                packed = self.surfels if name == "peel" else self.gaussians
                fmt = " ".join(["4f"] * packed.vec4s) + " /i"
                buf = self._buffers["surfels" if name == "peel" else "gaussians"]
                self._vaos[key] = self.ctx.vertex_array(prog, [(buf, fmt, *packed.attribute_names())],
                                                        skip_errors=True)
            else:
                self._vaos[key] = self.ctx.vertex_array(prog, [])
        return prog, self._vaos[key]

    def targets(self, width: int, height: int) -> _Targets:
        if self._targets is None or self._targets.size != (width, height):
            if self._targets is not None:
                self._targets.release()
            self._targets = _Targets(self.ctx, width, height)
        return self._targets

    # ---- uniforms ---------------------------------------------------------------------------
    @staticmethod
    def _set(prog, name: str, value) -> None:
        if name in prog:
            u = prog[name]
            if isinstance(value, (bytes, bytearray)):
                u.write(value)
            else:
                u.value = value

    def _camera_uniforms(self, prog, camera) -> None:
        view = camera.world_to_camera().astype(np.float32)
        self._set(prog, "u_view", view.T.tobytes())  # column-major
        self._set(prog, "u_intr", (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)))
        self._set(prog, "u_size", (float(camera.width), float(camera.height)))
        self._set(prog, "u_campos", tuple(float(c) for c in camera.center))
        self._set(prog, "u_near", float(self.settings.near))

    def depth_range(self, camera) -> tuple[float, float]:
        """(near, far) of the depth key for this camera: far encloses the model and its margins."""
        centre, radius = self._bounds
        far = float(np.linalg.norm(np.asarray(camera.center) - centre)) + radius + self._max_eps
        near = self.settings.near
        return near, max(far * 1.05, near * 4.0)

    # ---- one frame ----------------------------------------------------------------------------
    def draw(self, camera, *, num_layers: int | None = None, rim_weight: float | None = None,
             mode: str = "all", layer: int = 0, background=None, screen=None,
             timing: bool | Literal["deferred"] = False) -> None:
        """Render one frame; the image stays on the GPU (:meth:`read`) or goes to ``screen``
        (a moderngl framebuffer, e.g. ``ctx.screen`` of a window: drawn with row 0 at the top).

        num_layers, rim_weight: override the settings (K = 1 and w = 255 is GES's renderer).
        mode: one of :data:`VIEW_MODES`; layer: 0-based layer for the ``layer``/``depth`` modes.
        background: linear RGB (default: the settings', else black).
        timing: measure each pass with GL_TIME_ELAPSED queries into :attr:`timing`: ``True`` reads
            them at once (this frame's times; the CPU waits for the GPU), ``"deferred"`` reads
            the queries of the frame drawn two frames earlier (no stall: what a viewer wants;
            :attr:`timing` is None for the first two frames).
        """
        mgl, ctx = self.mgl, self.ctx
        K = int(num_layers or self.settings.num_layers)
        if not 1 <= K <= 4:
            raise ValueError(f"num_layers must be 1..4, got {K}")
        if mode not in VIEW_MODES:
            raise ValueError(f"mode must be one of {VIEW_MODES}, got {mode!r}")
        w = float(rim_weight if rim_weight is not None else self.settings.rim_weight)
        bg = tuple(float(c) for c in (background if background is not None else
                                       (self.settings.background or (0.0, 0.0, 0.0))))
        tg = self.targets(camera.width, camera.height)
        tg.layers(K)
        near, far = self.depth_range(camera)
        depth_map = (math.log(near), 1.0 / math.log(far / near))
        centre, radius = self._bounds
        dist = float(np.linalg.norm(np.asarray(camera.center) - centre))
        shown_depth = (max(near, dist - radius), max(dist + radius, near * 2.0))  # the depth view's range
        queries = self._timer_queries(deferred=timing == "deferred") if timing else None
        if timing and queries is None:
            self.timing = FrameTiming(None, None, None, None)

        def timed(i, fn):
            if queries is None:
                fn()
            else:
                with queries[i]:
                    fn()

        ctx.disable(mgl.BLEND | mgl.CULL_FACE)
        ctx.enable(mgl.DEPTH_TEST)

        def peel():
            prog, vao = self._vao("peel", K)
            self._camera_uniforms(prog, camera)
            self._set(prog, "u_depth_map", depth_map)
            self._set(prog, "u_w", w)
            self._set(prog, "u_near", float(near))
            self._set(prog, "u_prev_key", 0)
            ctx.depth_func = "<"
            draw_surfels = mode != "gaussians" and self.surfels.count > 0
            for k in range(K):
                fbo = tg.peel[k]
                fbo.depth_mask = True
                fbo.use()
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                if not draw_surfels:
                    continue
                if k > 0:
                    tg.key[k - 1].use(0)
                self._set(prog, "u_layer", k)
                vao.render(mgl.TRIANGLE_STRIP, vertices=4, instances=self.surfels.count)

        want_dt2 = K == 4 or mode in ("transmittance", "layers")
        blend_targets = (K >= 2 or want_dt2, want_dt2)

        def blend():
            prog, vao = self._vao("blend", K, DP_BLEND_DT=int(blend_targets[0]), DP_BLEND_DT2=int(blend_targets[1]))
            self._set(prog, "u_depth_map", depth_map)
            self._set(prog, "u_bg", bg)
            for k in range(K):
                tg.col[k].use(2 * k)
                tg.key[k].use(2 * k + 1)
                self._set(prog, f"u_col{k}", 2 * k)
                self._set(prog, f"u_key{k}", 2 * k + 1)
            ctx.depth_func = "1"  # GL_ALWAYS: every pixel gets its culling depth
            fbo = tg.blend[blend_targets]
            fbo.depth_mask = True
            fbo.use()
            vao.render(mgl.TRIANGLES, vertices=3)

        def gaussians():
            if mode == "surfels" or self.gaussians.count == 0:
                return
            prog, vao = self._vao("gaussian", K)
            self._camera_uniforms(prog, camera)
            self._set(prog, "u_depth_map", depth_map)
            tg.dt.use(0)
            tg.dt2.use(1)
            self._set(prog, "u_dt", 0)
            self._set(prog, "u_dt2", 1)
            ctx.depth_func = "<"
            tg.gauss.depth_mask = False
            tg.gauss.use()
            ctx.enable(mgl.BLEND)
            ctx.blend_func = mgl.ONE, mgl.ONE
            ctx.blend_equation = mgl.FUNC_ADD
            vao.render(mgl.TRIANGLE_STRIP, vertices=4, instances=self.gaussians.count)
            ctx.disable(mgl.BLEND)
            tg.gauss.depth_mask = True

        def display():
            prog, vao = self._vao("display", K, DP_DISPLAY_MODE=_DISPLAY_MODE[mode])
            tg.acc.use(0)
            tg.dt.use(1)
            tg.dt2.use(2)
            lk = min(max(int(layer), 0), K - 1)
            tg.col[lk].use(3)
            tg.key[lk].use(4)
            for i, name in enumerate(("u_acc", "u_dt", "u_dt2", "u_layer_col", "u_layer_key")):
                self._set(prog, name, i)
            self._set(prog, "u_bg", bg)
            self._set(prog, "u_depth_map", depth_map)
            self._set(prog, "u_depth_range", shown_depth)
            ctx.disable(mgl.DEPTH_TEST)
            if screen is None:
                self._set(prog, "u_flip", 0)
                tg.final.use()
            else:
                self._set(prog, "u_flip", 1)
                screen.viewport = (0, 0, camera.width, camera.height)
                screen.use()
            vao.render(mgl.TRIANGLES, vertices=3)

        timed(0, peel)
        timed(1, blend)
        timed(2, gaussians)
        timed(3, display)
        if queries is not None:
            if timing == "deferred":
                self._pending.append(queries)
                self.timing = _timing(self._pending.pop(0)) if len(self._pending) > 2 else None
            else:
                self.timing = _timing(queries)

    @property
    def has_timer_queries(self) -> bool:
        """Whether the driver offers GL_TIME_ELAPSED queries (creates them on first use)."""
        if self._queries is None:
            self._timer_queries(deferred=True)
        return bool(self._queries)

    def _timer_queries(self, deferred: bool = False):
        """Four GL_TIME_ELAPSED queries (one per pass); a ring of three sets when deferred."""
        if self._queries is None:
            try:
                self._queries = [[self.ctx.query(time=True) for _ in range(4)] for _ in range(3)]
            except Exception:
                self._queries = []
        if not self._queries:
            return None
        if not deferred:
            self._pending.clear()
            return self._queries[0]
        busy = [id(p) for p in self._pending]
        return next(q for q in self._queries if id(q) not in busy)

    def read(self) -> np.ndarray:
        """(H, W, 3) float32 linear RGB of the last :meth:`draw` into the offscreen target
        (row 0 = the image's top row, as the training renderer)."""
        tg = self._targets
        raw = np.frombuffer(tg.out.read(), dtype=np.float32).reshape(tg.size[1], tg.size[0], 4)
        return raw[..., :3].copy()

    def read_layer(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Peeled layer ``k`` (0-based) of the last frame: colour (H, W, 4) = (c.rgb, A) and key
        (H, W, 4) = (depth key q, surfel id + 1 (0 = empty), view depth + margin D_k + eps_k, T_k).
        Behind an opaque layer (T = 0) the later layers stay empty: nothing there changes the image."""
        tg = self._targets
        h, w = tg.size[1], tg.size[0]
        col = np.frombuffer(tg.col[k].read(), dtype=np.float16).reshape(h, w, 4).astype(np.float32)
        key = np.frombuffer(tg.key[k].read(), dtype=np.float32).reshape(h, w, 4).copy()
        return col, key

    def render(self, camera, **kw) -> np.ndarray:
        """:meth:`draw` then :meth:`read`: (H, W, 3) float32, not clamped."""
        self.draw(camera, **kw)
        return self.read()

    def finish(self) -> None:
        self.ctx.finish()

    def release(self) -> None:
        if self._targets is not None:
            self._targets.release()
            self._targets = None
        for obj in (*self._vaos.values(), *self._programs.values(), *self._buffers.values()):
            obj.release()  # (moderngl queries have no release; they go with the context)
        self._vaos.clear()
        self._programs.clear()
        self._buffers.clear()
        self._queries = None
        self._pending.clear()
        if self._owns_ctx:  # a context this renderer made goes with it
            self.ctx.release()
