"""Procedural meshes and the layout of the built-in scene.

World frame: Blender/NeRF-Synthetic style, +z up. The ground top is at ``z = GROUND_Z`` and every
object lies inside the cube ``[-1.3, 1.3]^3`` (so 3DGS-style random initialisation boxes still
contain the scene).

Every mesh carries, per vertex, a world position, a world unit normal and a "texture coordinate"
``loc`` (3 floats): the position in the object's own frame (solid textures are evaluated there,
so they stick to the object) or, for leaves, ``(x along the leaf in [0,1], y across in [-1,1], 0)``.
Textures themselves are evaluated per fragment in GLSL (see :mod:`.shaders`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GROUND_Z = -0.5
"""Height of the ground's top surface."""


@dataclass
class Material:
    """Uniforms of the fragment shader for one object (colours are linear RGB in [0, 1])."""

    kind: int
    """Texture program: 0 ground, 1 striped box, 2 noise sphere, 3 glossy smooth, 4 plain, 5 leaf."""
    col_a: tuple[float, float, float]
    col_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    col_c: tuple[float, float, float] = (0.0, 0.0, 0.0)
    freq: float = 1.0
    """Texture frequency in cycles per scene unit (per leaf length for leaves)."""
    ks: float = 0.0
    """Blinn-Phong specular weight (0: purely diffuse, view-independent)."""
    shininess: float = 1.0
    two_sided: bool = False
    """Flip the normal towards the viewer (open, single-layer surfaces such as leaves)."""


@dataclass
class Mesh:
    """A triangle mesh in world space with one material."""

    name: str
    positions: np.ndarray
    """(V, 3) float32 world positions."""
    normals: np.ndarray
    """(V, 3) float32 world unit normals."""
    loc: np.ndarray
    """(V, 3) float32 texture coordinates (object-frame position, or leaf (x, y, 0))."""
    triangles: np.ndarray
    """(T, 3) uint32 vertex indices."""
    material: Material
    meta: dict = field(default_factory=dict)

    def vertex_data(self) -> np.ndarray:
        """(V, 9) float32 interleaved ``position, normal, loc`` for the GL vertex buffer."""
        return np.ascontiguousarray(np.hstack([self.positions, self.normals, self.loc]), dtype=np.float32)

    def triangle_areas(self) -> np.ndarray:
        """(T,) float64 areas ``|(b - a) x (c - a)| / 2``."""
        p = self.positions.astype(np.float64)
        a, b, c = (p[self.triangles[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


# ---------------------------------------------------------------------------- mesh builders
def _grid_triangles(nv: int, nu: int) -> np.ndarray:
    """Two triangles per cell of an (nv, nu) vertex grid stored row-major."""
    i, j = np.meshgrid(np.arange(nv - 1), np.arange(nu - 1), indexing="ij")
    a = (i * nu + j).ravel()
    b, c, d = a + 1, a + nu, a + nu + 1
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.uint32)


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def _grid_mesh(P: np.ndarray, N: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Flatten (nv, nu, 3) grids of positions/normals/locs into vertex arrays plus triangles."""
    nv, nu = P.shape[:2]
    return P.reshape(-1, 3), _normalize(N.reshape(-1, 3)), L.reshape(-1, 3), _grid_triangles(nv, nu)


def sphere(radius: float, nu: int = 48, nv: int = 24):
    """UV sphere around the origin; loc = the local position."""
    u = np.linspace(0.0, 2 * math.pi, nu + 1)
    v = np.linspace(0.0, math.pi, nv + 1)
    V, U = np.meshgrid(v, u, indexing="ij")
    N = np.stack([np.sin(V) * np.cos(U), np.sin(V) * np.sin(U), np.cos(V)], -1)
    P = radius * N
    return _grid_mesh(P, N, P)


def torus(major: float, minor: float, nu: int = 48, nv: int = 20):
    """Torus around the local z axis; loc = the local position."""
    u = np.linspace(0.0, 2 * math.pi, nu + 1)
    v = np.linspace(0.0, 2 * math.pi, nv + 1)
    V, U = np.meshgrid(v, u, indexing="ij")
    N = np.stack([np.cos(V) * np.cos(U), np.cos(V) * np.sin(U), np.sin(V)], -1)
    ring = np.stack([np.cos(U), np.sin(U), np.zeros_like(U)], -1)
    P = major * ring + minor * N
    return _grid_mesh(P, N, P)


def cylinder_side(radius: float, z0: float, z1: float, nu: int = 32):
    """Open cylinder along the local z axis from z0 to z1."""
    u = np.linspace(0.0, 2 * math.pi, nu + 1)
    z = np.array([z0, z1])
    Z, U = np.meshgrid(z, u, indexing="ij")
    N = np.stack([np.cos(U), np.sin(U), np.zeros_like(U)], -1)
    P = np.stack([radius * np.cos(U), radius * np.sin(U), Z], -1)
    return _grid_mesh(P, N, P)


def disc(radius: float, z: float, nu: int = 64, rings: int = 8):
    """Flat disc facing +z at height z (concentric rings, so no long sliver triangles)."""
    u = np.linspace(0.0, 2 * math.pi, nu + 1)
    r = np.linspace(0.0, radius, rings + 1)
    Rr, U = np.meshgrid(r, u, indexing="ij")
    P = np.stack([Rr * np.cos(U), Rr * np.sin(U), np.full_like(U, z)], -1)
    N = np.broadcast_to(np.array([0.0, 0.0, 1.0]), P.shape).copy()
    return _grid_mesh(P, N, P)


def open_box(size: tuple[float, float, float]):
    """Axis-aligned box centred at the origin without its bottom face (it rests on the ground).

    Each face is its own 4 vertices so the normals are flat.
    """
    hx, hy, hz = (0.5 * s for s in size)
    faces = [  # (normal, two in-plane axes u, v, with u x v = normal)
        ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
        ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
        ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
        ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
        ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ]
    h = np.array([hx, hy, hz])
    P, N, T = [], [], []
    for n, a, b in faces:
        n, a, b = (np.array(x, dtype=np.float64) for x in (n, a, b))
        c = n * h
        ea, eb = a * h, b * h
        quad = [c - ea - eb, c + ea - eb, c + ea + eb, c - ea + eb]
        base = len(P)
        P += quad
        N += [n] * 4
        T += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    P = np.array(P)
    return P, np.array(N), P.copy(), np.array(T, dtype=np.uint32)


def tube(curve: np.ndarray, radius: float, nu: int = 8):
    """Thin tube of constant radius along a polyline ``curve`` (K, 3); loc = world position.

    Ring frames are parallel-transported along the curve, so the tube does not twist.
    """
    K = len(curve)
    tang = np.gradient(curve, axis=0)
    tang = _normalize(tang)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n1 = [_normalize(np.cross(tang[0], ref))]
    for k in range(1, K):
        v = n1[-1] - tang[k] * np.dot(n1[-1], tang[k])
        n1.append(_normalize(v))
    n1 = np.array(n1)
    n2 = np.cross(tang, n1)
    u = np.linspace(0.0, 2 * math.pi, nu + 1)
    cu, su = np.cos(u)[None, :, None], np.sin(u)[None, :, None]
    N = cu * n1[:, None, :] + su * n2[:, None, :]
    P = curve[:, None, :] + radius * N
    return _grid_mesh(P, N, P)


def leaf(length: float, width: float, bend: float, cup: float, nx: int = 14, ny: int = 6):
    """Single-layer elliptic leaf in its local frame: base at the origin, along +x, normal ~ +z.

    Half-width profile ``w(x) = width/2 * sqrt(1 - (2x - 1)^2)`` (an ellipse); the blade bends
    down by ``bend * x^2`` and cups by ``cup * y^2``. loc = (x, y, 0) with x in [0, 1], y in [-1, 1].
    """
    x = np.linspace(0.0, 1.0, nx + 1)
    y = np.linspace(-1.0, 1.0, ny + 1)
    X, Y = np.meshgrid(x, y, indexing="ij")
    # A tiny floor keeps the tip rows non-degenerate so every vertex has a normal.
    w = 0.5 * width * np.sqrt(np.clip(1.0 - (2 * X - 1) ** 2, 0.0, 1.0)) + 1e-3 * width
    P = np.stack([length * X, w * Y, -bend * X**2 + cup * Y**2], -1)
    dPdx = np.gradient(P, axis=0)
    dPdy = np.gradient(P, axis=1)
    N = np.cross(dPdx, dPdy)
    L = np.stack([X, Y, np.zeros_like(X)], -1)
    return _grid_mesh(P, N, L)


# ---------------------------------------------------------------------------- placement
def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def place(name: str, parts, material: Material, R: np.ndarray | None = None, t=(0.0, 0.0, 0.0), **meta) -> Mesh:
    """Merge local-frame parts ``(P, N, L, T)`` and move them to the world: ``x_w = R x + t``."""
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    P, N, L, T, base = [], [], [], [], 0
    for p, n, l, tri in parts:
        P.append(p @ R.T + t)
        N.append(n @ R.T)
        L.append(l)
        T.append(tri + base)
        base += len(p)
    return Mesh(
        name=name,
        positions=np.concatenate(P).astype(np.float32),
        normals=_normalize(np.concatenate(N)).astype(np.float32),
        loc=np.concatenate(L).astype(np.float32),
        triangles=np.concatenate(T).astype(np.uint32),
        material=material,
        meta=meta,
    )


# ---------------------------------------------------------------------------- the scene
@dataclass
class SceneLayout:
    """All meshes plus the lighting of one seeded scene."""

    meshes: list[Mesh]
    light_dir: np.ndarray
    """(3,) unit vector towards the key light (world frame)."""
    fill_dir: np.ndarray
    """(3,) unit vector towards the weaker fill light."""
    noise_seed: int
    """32-bit seed of the GLSL value-noise hash."""

    def merged(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All meshes as one: positions (V,3) float32, unit normals (V,3) float32, triangles (T,3) uint32."""
        P = np.concatenate([m.positions for m in self.meshes]).astype(np.float32)
        N = np.concatenate([m.normals for m in self.meshes]).astype(np.float32)
        offsets = np.cumsum([0] + [len(m.positions) for m in self.meshes[:-1]])
        T = np.concatenate([m.triangles.astype(np.int64) + o for m, o in zip(self.meshes, offsets)])
        return P, N, T.astype(np.uint32)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min (3,), max (3,)) of all vertex positions."""
        P = np.concatenate([m.positions for m in self.meshes])
        return P.min(0), P.max(0)


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    """HSV -> linear RGB tuple (h in turns)."""
    h = h % 1.0
    i = int(h * 6.0)
    f = h * 6.0 - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i % 6]


def build_layout(seed: int) -> SceneLayout:
    """The built-in scene for ``seed``: same seed, same scene (numpy ``default_rng(seed)``).

    Contents: a checker/noise ground disc, a striped box, a noise-textured sphere, a glossy
    sphere and a glossy torus (Blinn-Phong highlights that move with the view), a wire fence
    (two posts, sagging wires, a guy wire) and a plant (curved stem with elliptic leaves). The
    objects stand close enough to occlude each other from most views.
    """
    rng = np.random.default_rng([seed, 0x5EED])  # own stream: independent of the camera/point draws
    jit = lambda s: rng.uniform(-s, s)  # noqa: E731
    hue = rng.uniform()
    meshes: list[Mesh] = []

    g = GROUND_Z
    ground_mat = Material(0, _hsv(hue + 0.08, 0.35, 0.85), _hsv(hue + 0.55, 0.45, 0.35), freq=6.0 + jit(0.8))
    meshes.append(place("ground", [disc(1.15, g), cylinder_side(1.15, g - 0.08, g, nu=64)], ground_mat))

    box_size = (0.5 + jit(0.05), 0.42 + jit(0.05), 0.5 + jit(0.08))
    box_mat = Material(
        1, _hsv(hue + 0.0, 0.8, 0.85), _hsv(hue + 0.33, 0.7, 0.8), _hsv(hue + 0.66, 0.1, 0.95), freq=9.0 + jit(1.0)
    )
    meshes.append(place(
        "striped_box", [open_box(box_size)], box_mat, R=rot_z(rng.uniform(0, math.pi)),
        t=(-0.45 + jit(0.08), -0.4 + jit(0.08), g + 0.5 * box_size[2]),
    ))

    r = 0.32 + jit(0.03)
    noise_mat = Material(
        2, _hsv(hue + 0.15, 0.85, 0.3), _hsv(hue + 0.45, 0.7, 0.75), _hsv(hue + 0.8, 0.6, 0.95), freq=5.0 + jit(0.5)
    )
    meshes.append(place("noise_sphere", [sphere(r)], noise_mat, R=rot_z(rng.uniform(0, 2 * math.pi)),
                        t=(0.5 + jit(0.08), -0.45 + jit(0.08), g + r)))

    r = 0.24 + jit(0.02)
    gloss_mat = Material(3, _hsv(hue + 0.6, 0.7, 0.55), _hsv(hue + 0.6, 0.5, 0.25), ks=0.8, shininess=30.0)
    meshes.append(place("glossy_sphere", [sphere(r)], gloss_mat, t=(0.05 + jit(0.06), -0.05 + jit(0.06), g + r)))

    R_t, r_t = 0.3 + jit(0.02), 0.075
    torus_mat = Material(3, _hsv(hue + 0.95, 0.8, 0.7), _hsv(hue + 0.05, 0.8, 0.35), ks=0.6, shininess=20.0)
    # Standing up (axis horizontal), resting on the ground.
    meshes.append(place("glossy_torus", [torus(R_t, r_t)], torus_mat,
                        R=rot_z(rng.uniform(0, math.pi)) @ rot_x(math.pi / 2),
                        t=(0.55 + jit(0.06), 0.42 + jit(0.06), g + R_t + r_t)))

    # Wire fence: two posts with sagging wires between them and a guy wire to the ground.
    metal = Material(4, (0.35, 0.35, 0.38), ks=0.35, shininess=20.0)
    wire_mat = Material(4, (0.08, 0.08, 0.09), ks=0.2, shininess=15.0)
    a = np.array([-1.0 + jit(0.05), 0.35 + jit(0.1)])
    b = np.array([-0.15 + jit(0.05), 0.95 + jit(0.05)])
    post_h = 0.9 + jit(0.05)
    for k, (x, y) in enumerate((a, b)):
        meshes.append(place(f"post_{k}", [cylinder_side(0.025, g, g + post_h, nu=12), disc(0.025, g + post_h, nu=12, rings=1)],
                            metal, t=(x, y, 0.0)))
    s = np.linspace(0.0, 1.0, 33)[:, None]
    for k, h in enumerate((0.35, 0.6, 0.85)):
        z0 = g + h * post_h
        sag = 0.06 + 0.04 * h
        curve = np.hstack([a + (b - a) * s, z0 - sag * 4 * s * (1 - s)])
        meshes.append(place(f"wire_{k}", [tube(curve, 0.009 + jit(0.002))], wire_mat))
    top = np.array([b[0], b[1], g + post_h])
    foot = np.array([b[0] + 0.35, b[1] - 0.1 + jit(0.05), g])
    meshes.append(place("guy_wire", [tube(top + (foot - top) * s, 0.007)], wire_mat))

    # Plant: curved stem and leaves attached along it.
    base = np.array([-0.55 + jit(0.05), 0.3 + jit(0.05), g])
    stem_h = 0.75 + jit(0.05)
    lean = rng.uniform(0, 2 * math.pi)
    ss = np.linspace(0.0, 1.0, 17)[:, None]
    stem = base + np.hstack([0.12 * ss**2 * math.cos(lean), 0.12 * ss**2 * math.sin(lean), stem_h * ss])
    stem_mat = Material(4, (0.25, 0.4, 0.12), ks=0.05, shininess=8.0)
    meshes.append(place("stem", [tube(stem, 0.012)], stem_mat))
    n_leaves = 7
    for k in range(n_leaves):
        f = 0.25 + 0.72 * k / (n_leaves - 1)
        i = int(round(f * (len(stem) - 1)))
        yaw = k * 2.39996 + rng.uniform(-0.4, 0.4)  # golden-angle phyllotaxis
        pitch = rng.uniform(0.25, 0.65)  # leaves rise above the horizontal
        length = rng.uniform(0.24, 0.34) * (1.1 - 0.3 * f)
        leaf_mat = Material(
            5, _hsv(0.22 + jit(0.04), 0.8, 0.3), _hsv(0.25 + jit(0.04), 0.75, 0.6), (0.75, 0.85, 0.4),
            freq=9.0, ks=0.15, shininess=12.0, two_sided=True,
        )
        parts = [leaf(length, length * rng.uniform(0.35, 0.5), bend=0.08 * length / 0.3, cup=0.01)]
        meshes.append(place(f"leaf_{k}", parts, leaf_mat, R=rot_z(yaw) @ rot_y(-pitch), t=stem[i]))

    def unit(v):
        v = np.asarray(v, dtype=np.float64)
        return v / np.linalg.norm(v)

    az = rng.uniform(0, 2 * math.pi)
    light = unit([math.cos(az), math.sin(az), 1.2])
    fill = unit([-math.cos(az + 0.7), -math.sin(az + 0.7), 0.6])
    noise_seed = int(rng.integers(0, 2**32 - 1))
    return SceneLayout(meshes=meshes, light_dir=light, fill_dir=fill, noise_seed=noise_seed)


def sample_surface(layout: SceneLayout, n: int, rng: np.random.Generator):
    """Area-uniform samples on all triangles of the scene.

    Returns:
        positions (n, 3) float64, normals (n, 3) float64 (interpolated vertex normals),
        loc (n, 3) float32, mesh index (n,) int64 — sorted by mesh index.
    """
    areas = [m.triangle_areas() for m in layout.meshes]
    mesh_area = np.array([a.sum() for a in areas])
    counts = rng.multinomial(n, mesh_area / mesh_area.sum()) if n > 0 else np.zeros(len(areas), dtype=np.int64)
    P, N, L, I = [], [], [], []
    for k, (m, a, c) in enumerate(zip(layout.meshes, areas, counts)):
        if c == 0:
            continue
        tri = m.triangles[rng.choice(len(a), size=c, p=a / a.sum())]
        u, v = rng.uniform(size=(2, c))
        flip = u + v > 1.0  # fold the unit square onto the triangle: uniform barycentrics
        u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
        w = np.stack([1.0 - u - v, u, v], 1)[:, :, None]

        def interp(attr):
            return (attr[tri].astype(np.float64) * w).sum(1)

        P.append(interp(m.positions))
        N.append(_normalize(interp(m.normals)))
        L.append(interp(m.loc))
        I.append(np.full(c, k, dtype=np.int64))
    if not P:
        z = np.zeros((0, 3))
        return z, z.copy(), z.astype(np.float32), np.zeros(0, dtype=np.int64)
    return np.concatenate(P), np.concatenate(N), np.concatenate(L).astype(np.float32), np.concatenate(I)
