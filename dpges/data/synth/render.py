"""Headless OpenGL renderer of a :class:`~.geometry.SceneLayout` (moderngl, EGL, GL 3.3 core).

Colour is rendered at ``samples`` times the image size and box-filtered down (supersampling;
alpha = fraction of covered sub-samples). Depth and normals come from a second pass at the image
size, so each is the exact value at the pixel centre ``(i + 0.5, j + 0.5)`` rather than a blend.
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera
from .config import SynthError
from .geometry import SceneLayout
from .shaders import BOX_FRAGMENT, BOX_VERTEX, POINT_FRAGMENT, POINT_VERTEX, VIEW_FRAGMENT, VIEW_VERTEX


def gl_projection(cam: Camera) -> np.ndarray:
    """(4, 4) matrix from OpenCV camera coordinates ``(x, y, z, 1)`` to GL clip space.

    Chosen so that the NDC of a point is exactly ``(2u/W - 1, 1 - 2v/H)`` with
    ``u = fx x/z + cx``, ``v = fy y/z + cy`` (the camera's pixel frame, pixel centres at +0.5; the
    image's top row is NDC y = +1, i.e. the last row GL reads back), ``w_clip = z``, and the
    depth range ``[near, far]`` maps to NDC z ``[-1, 1]``.
    """
    W, H, n, f = cam.width, cam.height, cam.near, cam.far
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * cam.fx / W
    P[0, 2] = 2.0 * cam.cx / W - 1.0
    P[1, 1] = -2.0 * cam.fy / H
    P[1, 2] = 1.0 - 2.0 * cam.cy / H
    P[2, 2] = (f + n) / (f - n)
    P[2, 3] = -2.0 * f * n / (f - n)
    P[3, 2] = 1.0
    return P


def _gl_mat(M: np.ndarray) -> bytes:
    """Column-major float32 bytes, as GLSL ``mat4`` uniforms expect."""
    return np.ascontiguousarray(np.asarray(M, dtype=np.float32).T).tobytes()


def create_context():
    """A standalone headless GL >= 3.3 context through EGL, or a :class:`SynthError` saying why not."""
    try:
        import moderngl
    except ImportError as e:  # pragma: no cover - moderngl is a hard dependency
        raise SynthError(f"dpges synth needs moderngl (pip install moderngl glcontext): {e}") from e
    try:
        from dpges.gl.context import create_headless_context

        return create_headless_context(require=330)
    except Exception as e:
        raise SynthError(
            "dpges synth could not create a headless OpenGL 3.3 context through EGL "
            f"({type(e).__name__}: {e}). Install the EGL/GL loader libraries "
            "(Debian/Ubuntu: apt-get install -y --no-install-recommends libegl1 libgl1) and a driver "
            "(Mesa's llvmpipe works without a GPU)."
        ) from e


class SceneRenderer:
    """Uploads a layout once, then renders views and point colours.

    Use as a context manager (or call :meth:`release`) so the GL context is freed.
    """

    def __init__(self, layout: SceneLayout):
        import moderngl

        self.layout = layout
        self.ctx = create_context()
        self.renderer_name = f"{self.ctx.info.get('GL_RENDERER', '?')} ({self.ctx.info.get('GL_VERSION', '?')})"
        self._max_size = int(min(self.ctx.info.get("GL_MAX_TEXTURE_SIZE", 8192),
                                 self.ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 8192)))
        self._moderngl = moderngl
        self.view_prog = self.ctx.program(vertex_shader=VIEW_VERTEX.strip(), fragment_shader=VIEW_FRAGMENT.strip())
        self.point_prog = self.ctx.program(vertex_shader=POINT_VERTEX.strip(), fragment_shader=POINT_FRAGMENT.strip())
        self.box_prog = self.ctx.program(vertex_shader=BOX_VERTEX.strip(), fragment_shader=BOX_FRAGMENT.strip())
        self.box_vao = self.ctx.vertex_array(self.box_prog, [])
        for prog in (self.view_prog, self.point_prog):
            self._set(prog, "u_light_dir", tuple(float(x) for x in layout.light_dir))
            self._set(prog, "u_fill_dir", tuple(float(x) for x in layout.fill_dir))
            self._set(prog, "u_seed", int(layout.noise_seed))
        self._vaos = []
        for m in layout.meshes:
            vbo = self.ctx.buffer(m.vertex_data().tobytes())
            ibo = self.ctx.buffer(np.ascontiguousarray(m.triangles, dtype=np.uint32).tobytes())
            vao = self.ctx.vertex_array(self.view_prog, [(vbo, "3f 3f 3f", "in_pos", "in_nrm", "in_loc")],
                                        index_buffer=ibo, index_element_size=4)
            self._vaos.append((vao, vbo, ibo))
        self._fbos: dict = {}

    # -------------------------------------------------------------- helpers
    @staticmethod
    def _set(prog, name: str, value) -> None:
        # The GLSL compiler drops unused uniforms; setting those is a no-op, not an error.
        if name in prog:
            if isinstance(value, bytes):
                prog[name].write(value)
            else:
                prog[name].value = value

    def _set_material(self, prog, mat) -> None:
        self._set(prog, "u_mat", int(mat.kind))
        self._set(prog, "u_col_a", tuple(float(c) for c in mat.col_a))
        self._set(prog, "u_col_b", tuple(float(c) for c in mat.col_b))
        self._set(prog, "u_col_c", tuple(float(c) for c in mat.col_c))
        self._set(prog, "u_freq", float(mat.freq))
        self._set(prog, "u_ks", float(mat.ks))
        self._set(prog, "u_shininess", float(mat.shininess))
        self._set(prog, "u_two_sided", int(bool(mat.two_sided)))

    def _framebuffer(self, width: int, height: int, with_maps: bool):
        key = (width, height, with_maps)
        if key not in self._fbos:
            if max(width, height) > self._max_size:
                raise SynthError(
                    f"synth: render target {width}x{height} exceeds this GL's limit {self._max_size}; "
                    "lower --samples or the image size"
                )
            n = 3 if with_maps else 1
            # 1 colour, or colour + depth (r32f) + normal; float targets keep full precision.
            atts = [self.ctx.texture((width, height), 4, dtype="f4")]
            if with_maps:
                atts += [self.ctx.texture((width, height), 1, dtype="f4"),
                         self.ctx.texture((width, height), 4, dtype="f4")]
            depth = self.ctx.depth_renderbuffer((width, height))
            self._fbos[key] = (self.ctx.framebuffer(color_attachments=atts[:n], depth_attachment=depth), atts, depth)
        return self._fbos[key][0]

    def _draw(self, fbo, cam: Camera) -> None:
        mgl = self._moderngl
        fbo.use()
        self.ctx.viewport = (0, 0, cam.width, cam.height)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(mgl.DEPTH_TEST)
        self.ctx.disable(mgl.CULL_FACE)  # thin leaves and open surfaces are seen from both sides
        prog = self.view_prog
        self._set(prog, "u_w2c", _gl_mat(cam.world_to_camera()))
        self._set(prog, "u_proj", _gl_mat(gl_projection(cam)))
        self._set(prog, "u_cam_pos", tuple(float(x) for x in cam.center))
        # Small objects first, the ground (mesh 0) last: llvmpipe's early depth test then skips
        # shading most hidden ground fragments. The depth test makes the order irrelevant to the result.
        for mesh, (vao, _, _) in reversed(list(zip(self.layout.meshes, self._vaos))):
            self._set_material(prog, mesh.material)
            vao.render(mgl.TRIANGLES)

    @staticmethod
    def _read(fbo, attachment: int, components: int, width: int, height: int) -> np.ndarray:
        data = fbo.read(components=components, attachment=attachment, dtype="f4")
        img = np.frombuffer(data, dtype=np.float32).reshape(height, width, components)
        return np.flipud(img)  # GL rows start at the bottom; image rows at the top

    # -------------------------------------------------------------- public
    def render_color(self, cam: Camera, samples: int) -> tuple[np.ndarray, np.ndarray]:
        """Antialiased colour of one view.

        Returns:
            premultiplied RGB (H, W, 3) float32 (mean of the covered sub-samples' colours times
            coverage) and coverage alpha (H, W) float32 in [0, 1].
        """
        W, H = cam.width, cam.height
        big = cam.resized(W * samples, H * samples)
        fbo = self._framebuffer(big.width, big.height, with_maps=False)
        self._draw(fbo, big)
        if samples == 1:
            img = self._read(fbo, 0, 4, W, H)
            return np.ascontiguousarray(img[..., :3]), np.ascontiguousarray(img[..., 3])
        # Box filter on the GPU: sub-sample colours were written with alpha 1 on a (0,0,0,0)
        # clear, so the mean is premultiplied colour and its alpha is the coverage.
        src = self._fbos[(big.width, big.height, False)][1][0]
        small = self._framebuffer(W, H, with_maps=False)
        small.use()
        self.ctx.viewport = (0, 0, W, H)
        self.ctx.disable(self._moderngl.DEPTH_TEST)
        src.use(location=0)
        self._set(self.box_prog, "u_src", 0)
        self._set(self.box_prog, "u_factor", int(samples))
        self.box_vao.render(self._moderngl.TRIANGLES, vertices=3)
        img = self._read(small, 0, 4, W, H)
        return np.ascontiguousarray(img[..., :3]), np.ascontiguousarray(img[..., 3])

    def render_maps(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Depth (H, W) float32 view-space z and normals (H, W, 3) float32 (world, unit, facing
        the camera) at the pixel centres; both 0 where the centre ray hits nothing."""
        fbo = self._framebuffer(cam.width, cam.height, with_maps=True)
        self._draw(fbo, cam)
        depth = self._read(fbo, 1, 1, cam.width, cam.height)[..., 0]
        normal = self._read(fbo, 2, 4, cam.width, cam.height)[..., :3]
        n = np.linalg.norm(normal, axis=-1, keepdims=True)
        normal = np.where(n > 0, normal / np.maximum(n, 1e-12), 0.0)
        return np.ascontiguousarray(depth, dtype=np.float32), np.ascontiguousarray(normal, dtype=np.float32)

    def point_colors(self, normals: np.ndarray, loc: np.ndarray, mesh_index: np.ndarray) -> np.ndarray:
        """Diffuse (view-independent) shaded colour of surface samples, by the same shader code.

        Args:
            normals: (N, 3) world unit normals; loc: (N, 3) texture coordinates;
            mesh_index: (N,) mesh of each sample, sorted ascending.
        Returns:
            (N, 3) float32 linear RGB in [0, 1].
        """
        mgl = self._moderngl
        n = len(normals)
        if n == 0:
            return np.zeros((0, 3), dtype=np.float32)
        if np.any(np.diff(mesh_index) < 0):
            raise ValueError("point_colors: mesh_index must be sorted")
        gw = min(n, 2048)
        gh = -(-n // gw)
        if gh > self._max_size:
            raise SynthError(f"synth: too many points for one colour pass ({n}); lower --num-points")
        tex = self.ctx.texture((gw, gh), 4, dtype="f4")
        fbo = self.ctx.framebuffer(color_attachments=[tex])
        data = np.ascontiguousarray(np.hstack([normals, loc]), dtype=np.float32)
        vbo = self.ctx.buffer(data.tobytes())
        vao = self.ctx.vertex_array(self.point_prog, [(vbo, "3f 3f", "in_nrm", "in_loc")])
        try:
            fbo.use()
            self.ctx.viewport = (0, 0, gw, gh)
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            self.ctx.disable(mgl.DEPTH_TEST)
            self.ctx.point_size = 1.0
            self._set(self.point_prog, "u_grid", (gw, gh))
            starts = np.searchsorted(mesh_index, np.arange(len(self.layout.meshes) + 1))
            for k, mesh in enumerate(self.layout.meshes):
                a, b = int(starts[k]), int(starts[k + 1])
                if b > a:
                    self._set_material(self.point_prog, mesh.material)
                    vao.render(mgl.POINTS, vertices=b - a, first=a)  # gl_VertexID runs a..b-1
            out = np.frombuffer(fbo.read(components=4, dtype="f4"), dtype=np.float32).reshape(gh * gw, 4)
        finally:
            for obj in (vao, vbo, fbo, tex):
                obj.release()
        if not np.all(out[:n, 3] == 1.0):
            raise SynthError("synth: the point-colour pass missed some points (GL driver problem)")
        return np.ascontiguousarray(out[:n, :3])

    def release(self) -> None:
        for vao, vbo, ibo in self._vaos:
            vao.release()
            vbo.release()
            ibo.release()
        for fbo, atts, depth in self._fbos.values():
            fbo.release()
            for t in atts:
                t.release()
            depth.release()
        self._vaos, self._fbos = [], {}
        for obj in (self.box_vao, self.view_prog, self.point_prog, self.box_prog):
            obj.release()
        self.ctx.release()

    def __enter__(self) -> "SceneRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
