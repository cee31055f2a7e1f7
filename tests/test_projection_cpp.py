"""Compiled surfel / Gaussian projection (csrc/projection.cpp) against the PyTorch reference.

Scenes mix ordinary primitives with the hard cases: centres behind the camera and a hair in
front of / behind the near plane, far outside the image and just outside it (box still hitting
it), huge scales (surfel discs crossing the camera plane -> unbounded boxes; Gaussians covering
the image), tiny scales, flat Gaussians, Gaussians beyond the Jacobian clamp, quaternions with
norms from 1e-3 to 1e3, and surfels seen from behind (normal flip).

* valid flags, and the Gaussians' integer radii, must agree exactly (the box decisions are taken
  on the same formulas and the same dtype-cast constants); surfel radii (not integers) to
  rounding, in pixels (their formula cancels for small discs, on both paths).
* every other output and the gradients w.r.t. means, quats, scales, opacities (random upstream
  gradients on every differentiable output) agree per primitive: max |a - b| over a primitive's
  row <= rtol * (max |b| over that row + FLOOR * max |b| over the tensor).  Per row rather than
  per tensor so that the 1e3x-scaled primitives cannot hide errors on the others.
  float64: rtol = F64_RTOL (measured worst ~1e-12), except the gradients of the 1e3x Gaussians
  with the mip filter, HUGE_F64_RTOL: there the reference's chain rule through the opacity
  compensation loses ~7 digits and the kernel uses a cancellation-free closed form.
  float32: rtol = F32_RTOL (measured worst ~1e-5, on flat Gaussians whose det = a c - b^2
  cancels); a row whose float32 *reference* is worse than that (the same coef cancellation,
  Gaussians of >= 20 px with the filter) may instead match the float64 reference to F32_RTOL.
* invalid primitives: zero outputs and exactly zero gradients on both paths.
* gradcheck of the compiled op (float64, one thread), thread-count independence (bitwise).
"""

from __future__ import annotations

import pytest
import torch
from torch.autograd import gradcheck

from kernel_scenes import random_camera, random_gaussians, random_surfels
from dpges.kernels._build import load_extension
from dpges.kernels._projection_cpp import EXT
from dpges.kernels.composite import GaussianParams, RenderOptions, SurfelParams, render_dpges
from dpges.kernels.projection import camera_position, project_gaussians, project_surfels, quat_to_rotmat

F64, F32 = torch.float64, torch.float32
F64_RTOL = 1e-10
F32_RTOL = 1e-5
#: float64, gradients of the 1e3x Gaussians with the filter (see test_gaussians_match_reference)
HUGE_F64_RTOL = 1e-8
#: floor of the per-row scale, relative to the tensor's largest magnitude
FLOOR = 1e-6
W, H = 40, 30
NEAR = 0.2


@pytest.fixture(scope="module", autouse=True)
def ext():
    return load_extension(*EXT)


@pytest.fixture
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# ----------------------------------------------------------------------------------------------
# scenes (built in float64, then cast)


def _world(V, Xc):
    """camera-space points (n,3) -> world: Rc^T (X - t)."""
    return (Xc - V[:3, 3]) @ V[:3, :3]


def _pixels_to_camera(K, px, py, z):
    return torch.stack([(px - K[0, 2]) * z / K[0, 0], (py - K[1, 2]) * z / K[1, 1], z], -1)


def _near_plane_points(V, K, n, g):
    """n points at depths NEAR (1 +- 1e-3), alternately in front / behind, inside the image."""
    sign = torch.tensor([1.0, -1.0], dtype=F64).repeat((n + 1) // 2)[:n]
    z = NEAR * (1 + 1e-3 * sign)
    px = W * (0.3 + 0.4 * torch.rand(n, generator=g, dtype=F64))
    py = H * (0.3 + 0.4 * torch.rand(n, generator=g, dtype=F64))
    return _world(V, _pixels_to_camera(K, px, py, z))


def _outside_points(V, K, n, g, dist_px):
    """n points at depth 3 whose projections lie ``dist_px`` outside the image (left/right/top/bottom)."""
    z = torch.full((n,), 3.0, dtype=F64)
    side = torch.arange(n) % 4
    t = torch.rand(n, generator=g, dtype=F64)
    px = torch.where(side == 0, -dist_px, torch.where(side == 1, W + dist_px, W * t))
    py = torch.where(side == 2, -dist_px, torch.where(side == 3, H + dist_px, H * t))
    return _world(V, _pixels_to_camera(K, px, py, z))


def _raw_quats(q, g):
    """Unnormalised: norms spread over 1e-3 .. 1e3."""
    return q * 10 ** (6 * torch.rand(q.shape[0], 1, generator=g, dtype=F64) - 3)


def surfel_scene(seed, dtype):
    """(means, quats, scales, viewmat, K) with 120 surfels; rows 0-9 behind the camera, 10-19 at the
    near plane (even rows in front), 20-27 far outside the image, 28-35 centre 3 px outside but the
    disc reaching in, 36-43 huge (1e3x: the disc crosses the camera plane), 44-51 tiny (1e-6x),
    every other surfel rotated by pi about its local x axis (seen from behind)."""
    V, K = random_camera(W, H, seed=seed)
    s = random_surfels(120, V, K, W, H, seed=seed, max_tilt_deg=89.0, sigma_px=(1.0, 3.0))
    means, quats, scales = s.means.clone(), s.quats.clone(), s.scales.clone()
    g = torch.Generator().manual_seed(seed + 100)
    w, x, y, z = quats.unbind(-1)
    quats[::2] = torch.stack([-x, w, z, -y], -1)[::2]
    quats = _raw_quats(quats, g)
    campos = camera_position(V)
    means[0:10] = 2 * campos - means[0:10]
    means[10:20] = _near_plane_points(V, K, 10, g)
    scales[10:20] = 0.01
    means[20:28] = _outside_points(V, K, 8, g, 3 * W)
    means[28:36] = _outside_points(V, K, 8, g, 3.0)
    scales[28:36] = 3.0 * 10 / float(K[0, 0])  # 10 px unit radius at depth 3
    scales[36:44] *= 1e3
    scales[44:52] *= 1e-6
    return [t.to(dtype) for t in (means, quats, scales, V, K)]


def gaussian_scene(seed, dtype):
    """(means, quats, scales, opacities, viewmat, K) with 160 Gaussians; rows 0-9 behind, 10-19 near
    plane (even in front), 20-27 far outside, 28-35 beyond the Jacobian clamp (|x/z| = 1.6 lim)
    with boxes reaching the image, 36-43 huge (1e3x), 44-51 tiny (1e-6x), 52-59 flat (one axis 1e-6x)."""
    V, K = random_camera(W, H, seed=seed)
    gs = random_gaussians(160, V, K, W, H, seed=seed, sigma_px=(0.5, 2.5))
    means, quats, scales, op = gs.means.clone(), gs.quats.clone(), gs.scales.clone(), gs.opacities.clone()
    g = torch.Generator().manual_seed(seed + 200)
    quats = _raw_quats(quats, g)
    campos = camera_position(V)
    means[0:10] = 2 * campos - means[0:10]
    means[10:20] = _near_plane_points(V, K, 10, g)
    means[20:28] = _outside_points(V, K, 8, g, 3 * W)
    lim = 1.3 * W / (2 * float(K[0, 0]))
    zc = torch.full((8,), 3.0, dtype=F64)
    sgn = torch.tensor([1.0, -1.0], dtype=F64).repeat(4)
    u = sgn * 1.6 * lim
    vy = 0.2 * torch.rand(8, generator=g, dtype=F64) - 0.1
    means[28:36] = _world(V, torch.stack([u * zc, vy * zc, zc], -1))
    # ~8 px largest sigma (box radius ~27 px > the 12 px gap), anisotropic so rotations matter
    scales[28:36] = 3.0 * 8.0 / float(K[0, 0]) * torch.tensor([1.0, 0.7, 0.4], dtype=F64)
    scales[36:44] *= 1e3
    scales[44:52] *= 1e-6
    scales[52:60, 2] *= 1e-6
    return [t.to(dtype) for t in (means, quats, scales, op, V, K)]


# ----------------------------------------------------------------------------------------------
# helpers


def _leaves(ts):
    return [t.detach().clone().requires_grad_(True) for t in ts]


SURF_OUT = ("transmats", "depths", "means2d", "normals")
GAUSS_OUT = ("means2d", "conics", "opacities", "depths")


def _run_surfels(inputs, backend, seed=0, outputs=SURF_OUT):
    means, quats, scales, V, K = inputs
    leaves = _leaves((means, quats, scales))
    p = project_surfels(*leaves, V, K, W, H, near=NEAR, backend=backend)
    return p, leaves, _grads(p, leaves, outputs, seed)


def _run_gaussians(inputs, backend, seed=0, mip=0.1, outputs=GAUSS_OUT):
    means, quats, scales, op, V, K = inputs
    leaves = _leaves((means, quats, scales, op))
    p = project_gaussians(*leaves, V, K, W, H, near=NEAR, mip=mip, backend=backend)
    return p, leaves, _grads(p, leaves, outputs, seed)


def _grads(p, leaves, outputs, seed):
    """Gradients of sum_o <g_o, o> with fixed random g_o on the named outputs."""
    gen = torch.Generator().manual_seed(seed + 7)
    outs = [getattr(p, n) for n in outputs]
    ups = [torch.randn(o.shape, generator=gen, dtype=F64).to(o.dtype) for o in outs]
    gr = torch.autograd.grad(outs, leaves, ups, allow_unused=True)
    return [torch.zeros_like(x) if q is None else q for q, x in zip(gr, leaves)]


def _truth(run, inp, *args):
    """The float64 reference on float32 inputs (exactly converted): (projection, grads), with the
    float64 valid flags asserted equal to ... the caller's; ``(None, [None]*k)`` for float64."""
    if inp[0].dtype == F64:
        return None, [None] * (len(inp) - 2)
    p, _, g = run([t.to(F64) for t in inp], "torch", *args)
    return p, g


def _rows_close(name, a, b, rtol, truth=None):
    """Per primitive (row): max |a - b| <= rtol * (max |b| in the row + FLOOR * max |b|).

    With ``truth`` (the float64 reference on the same inputs, for float32 ``a``, ``b``) a row also
    passes when ``a`` is within rtol of the truth instead.  That is for rows where the float32
    reference itself is off: the 1e3x Gaussians with the filter, whose coef = sqrt(det0 / (det1 +
    1e-6)) ~ 1 - 1e-7 has a gradient that the reference's chain rule computes as a difference of
    nearly equal terms (~1e-2 relative error in float32); the kernel uses a cancellation-free
    closed form.  At most a fifth of the rows may need it.
    Returns the worst relative error of the direct comparison.
    """
    a, b = a.detach().reshape(a.shape[0], -1).to(F64), b.detach().reshape(b.shape[0], -1).to(F64)
    assert torch.isfinite(a).all() and torch.isfinite(b).all(), name
    scale = b.abs().amax(1) + FLOOR * float(b.abs().max())
    err = (a - b).abs().amax(1)
    ok = err <= rtol * scale
    if truth is not None:
        t = truth.detach().reshape(a.shape[0], -1)
        rescue = ~ok & ((a - t).abs().amax(1) <= rtol * (t.abs().amax(1) + FLOOR * float(t.abs().max())))
        assert rescue.sum() <= a.shape[0] // 5, f"{name}: {int(rescue.sum())} ill-conditioned rows"
        ok = ok | rescue
    worst = float((err / scale.clamp_min(1e-300)).max()) if a.numel() else 0.0
    assert ok.all(), f"{name}: rows {(~ok).nonzero()[:, 0].tolist()[:10]} differ (worst rel {worst:.2e})"
    return worst


def _is_compiled(t):
    """The output came from the compiled op's autograd Function."""
    name = type(t.grad_fn).__name__ if t.grad_fn is not None else ""
    return name.startswith(("_SurfelsFn", "_GaussiansFn"))


# ----------------------------------------------------------------------------------------------
# surfels


@pytest.mark.parametrize("dtype,rtol", [(F64, F64_RTOL), (F32, F32_RTOL)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_surfels_match_reference(dtype, rtol, seed):
    inp = surfel_scene(seed, dtype)
    pt, _, gt = _run_surfels(inp, "torch", seed)
    pc, _, gc = _run_surfels(inp, "cpp", seed)
    p64, g64 = _truth(_run_surfels, inp, seed)
    assert _is_compiled(pc.transmats) and not _is_compiled(pt.transmats)
    assert torch.equal(pc.valid, pt.valid)
    v = pt.valid
    # the scene exercises what it claims to
    assert not v[0:10].any() and not v[20:28].any() and v[28:36].all()
    assert v[10:20:2].all() and not v[11:20:2].any()
    lo, hi = pt.means2d - pt.radii, pt.means2d + pt.radii
    covers = (lo[:, 0] <= 0) & (lo[:, 1] <= 0) & (hi[:, 0] >= W) & (hi[:, 1] >= H)
    assert covers[36:44].any()  # an unbounded (whole-image) box
    R = quat_to_rotmat(inp[1].to(F64))[:, :, 2].to(dtype)
    flipped = ((pt.normals * R).sum(-1) < 0) & v
    assert flipped.any() and (~flipped & v).any()
    assert v.sum() > 60
    for name in SURF_OUT:
        a, b = getattr(pc, name), getattr(pt, name)
        _rows_close(name, a, b, rtol, p64 and getattr(p64, name))
        assert (a[~v] == 0).all() and (b[~v] == 0).all(), name
    # The box half-width hx = sqrt(xc^2 - C*_00 / C*_22) cancels for small discs, in the
    # reference as much as here: hx^2 carries an absolute error ~ eps xc^2, so hx one of up to
    # sqrt(eps) |xc| pixels.  Radii are compared with that absolute bound.
    atol = 2 * torch.finfo(dtype).eps ** 0.5 * (W + H)
    assert ((pc.radii - pt.radii).abs() <= rtol * pt.radii + atol).all(), (pc.radii - pt.radii).abs().max()
    assert (pc.radii[~v] == 0).all()
    for name, a, b, t in zip(("d_means", "d_quats", "d_scales"), gc, gt, g64):
        _rows_close(name, a, b, rtol, t)
        assert (a[~v] == 0).all() and (b[~v] == 0).all(), name
        assert (a[v] != 0).any(), name


def test_surfels_partial_upstream_gradients():
    """Only some outputs receive a gradient (the kernel treats the missing ones as zero)."""
    inp = surfel_scene(3, F64)
    for outs in (("means2d",), ("normals",), ("transmats", "depths")):
        _, _, gt = _run_surfels(inp, "torch", 1, outs)
        _, _, gc = _run_surfels(inp, "cpp", 1, outs)
        for name, a, b in zip(("d_means", "d_quats", "d_scales"), gc, gt):
            _rows_close(f"{outs}:{name}", a, b, F64_RTOL)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_exactly_at_the_near_plane(dtype):
    """Identity camera: the camera depth is the input z exactly, so z == near is behind (invalid)
    and the next representable z in front (valid) on both paths."""
    V = torch.eye(4, dtype=dtype)
    K = torch.tensor([[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]], dtype=dtype)
    zn = torch.tensor(NEAR, dtype=dtype)
    z = torch.stack([zn, torch.nextafter(zn, torch.tensor(1.0, dtype=dtype)),
                     torch.nextafter(zn, torch.tensor(0.0, dtype=dtype))])
    means = torch.stack([0.01 * torch.ones(3, dtype=dtype), -0.01 * torch.ones(3, dtype=dtype), z], -1)
    q = torch.tensor([[1.0, 0.1, 0.2, 0.3]], dtype=dtype).expand(3, 4).contiguous()
    s2 = torch.full((3, 2), 1e-3, dtype=dtype)
    s3 = torch.full((3, 3), 1e-3, dtype=dtype)
    op = torch.full((3,), 0.5, dtype=dtype)
    for be in ("torch", "cpp"):
        sp = project_surfels(means, q, s2, V, K, W, H, near=NEAR, backend=be)
        gp = project_gaussians(means, q, s3, op, V, K, W, H, near=NEAR, backend=be)
        assert sp.valid.tolist() == [False, True, False], be
        assert gp.valid.tolist() == [False, True, False], be


def test_tiny_quaternion_norm_uses_the_clamped_normalisation():
    """|q| < 1e-12: F.normalize divides by the constant 1e-12 (R is then not a rotation); the
    gradient is dq = dqn / 1e-12 on both paths."""
    inp = surfel_scene(4, F64)
    inp[1] = inp[1].clone()
    inp[1][60:64] *= 1e-14 / inp[1][60:64].norm(dim=1, keepdim=True)
    pt, _, gt = _run_surfels(inp, "torch", 2)
    pc, _, gc = _run_surfels(inp, "cpp", 2)
    assert torch.equal(pc.valid, pt.valid) and pt.valid[60:64].any()
    for name, a, b in zip(("d_means", "d_quats", "d_scales"), gc, gt):
        _rows_close(name, a, b, F64_RTOL)
    assert gt[1][60:64].abs().max() > 1e9  # the 1/eps branch really ran


# ----------------------------------------------------------------------------------------------
# Gaussians


@pytest.mark.parametrize("dtype,rtol", [(F64, F64_RTOL), (F32, F32_RTOL)])
@pytest.mark.parametrize("mip", [0.1, None])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gaussians_match_reference(dtype, rtol, mip, seed):
    inp = gaussian_scene(seed, dtype)
    pt, _, gt = _run_gaussians(inp, "torch", seed, mip)
    pc, _, gc = _run_gaussians(inp, "cpp", seed, mip)
    p64, g64 = _truth(_run_gaussians, inp, seed, mip)
    assert _is_compiled(pc.conics) and not _is_compiled(pt.conics)
    assert torch.equal(pc.valid, pt.valid)
    assert torch.equal(pc.radii, pt.radii)  # integers, exactly
    v = pt.valid
    assert not v[0:10].any() and not v[20:28].any() and v[28:36].all() and v[36:44].all()
    assert v[10:20:2].all() and not v[11:20:2].any()
    pcam = inp[0].to(F64) @ inp[4].to(F64)[:3, :3].T + inp[4].to(F64)[:3, 3]
    lim = 1.3 * W / (2 * float(inp[5][0, 0]))
    assert ((pcam[:, 0] / pcam[:, 2]).abs()[28:36] > lim).all() and v.sum() > 100
    for name in GAUSS_OUT:
        a, b = getattr(pc, name), getattr(pt, name)
        _rows_close(name, a, b, rtol, p64 and getattr(p64, name))
        assert (a[~v] == 0).all() and (b[~v] == 0).all(), name
    huge = torch.zeros(v.shape[0], dtype=torch.bool)
    huge[36:44] = True
    for name, a, b, t in zip(("d_means", "d_quats", "d_scales", "d_opacities"), gc, gt, g64):
        if dtype == F64 and mip is not None:
            # The reference's chain rule through coef loses ~7 digits on the 1e3x Gaussians
            # (coef ~ 1 - 1e-7; the kernel's closed form does not): looser there.
            _rows_close(name, a[~huge], b[~huge], rtol)
            _rows_close(name + "[huge]", a[huge], b[huge], HUGE_F64_RTOL)
        else:
            _rows_close(name, a, b, rtol, t)
        assert (a[~v] == 0).all() and (b[~v] == 0).all(), name
        assert (a[v] != 0).any(), name
    if mip is None:
        assert torch.equal(pc.opacities[v], inp[3][v])


def test_gaussians_partial_upstream_gradients():
    inp = gaussian_scene(3, F64)
    for outs in (("conics",), ("opacities",), ("means2d", "depths")):
        _, _, gt = _run_gaussians(inp, "torch", 1, 0.1, outs)
        _, _, gc = _run_gaussians(inp, "cpp", 1, 0.1, outs)
        # the opacity alone reaches the geometry through coef only, which is ill-conditioned for the
        # 1e3x Gaussians (coef ~ 1 - 1e-7: ~1e-9 relative rounding in float64 on both paths)
        rtol = 1e-8 if outs == ("opacities",) else F64_RTOL
        for name, a, b in zip(("d_means", "d_quats", "d_scales", "d_opacities"), gc, gt):
            _rows_close(f"{outs}:{name}", a, b, rtol)


# ----------------------------------------------------------------------------------------------
# gradcheck, dispatch, threads


def test_gradcheck_compiled_projection(one_thread):
    V, K = random_camera(16, 16, seed=0)
    s = random_surfels(3, V, K, 16, 16, seed=0)
    q = s.quats.clone()
    w, x, y, z = q.unbind(-1)
    q[0] = torch.stack([-x, w, z, -y], -1)[0]  # one flipped normal

    def fs(m, q_, s_):
        p = project_surfels(m, q_, s_, V, K, 16, 16, backend="cpp")
        return p.transmats, p.means2d, p.normals, p.depths

    assert gradcheck(fs, _leaves((s.means, q, s.scales)))

    g = random_gaussians(4, V, K, 16, 16, seed=0)
    means, scales = g.means.clone(), g.scales.clone()
    # Gaussian 0 beyond the Jacobian clamp (x/z = 1.0 > lim = 0.75), large enough to stay valid
    pc0 = means[0] @ V[:3, :3].T + V[:3, 3]
    means[0] = means[0] + (pc0[2] - pc0[0]) * V[0, :3]
    scales[0] = scales[0] * 4.0
    pcam = means @ V[:3, :3].T + V[:3, 3]
    lim = 1.3 * 16 / (2 * float(K[0, 0]))
    u = (pcam[:, 0] / pcam[:, 2]).abs()
    assert u[0] > lim + 1e-3 and (u[1:] < lim - 1e-3).all()
    for mip in (0.1, None):
        def fg(m, q_, s_, o):
            p = project_gaussians(m, q_, s_, o, V, K, 16, 16, mip=mip, backend="cpp")
            return p.means2d, p.conics, p.opacities, p.depths

        assert project_gaussians(means, g.quats, scales, g.opacities, V, K, 16, 16, mip=mip).valid.all()
        assert gradcheck(fg, _leaves((means, g.quats, scales, g.opacities)))


@pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad=True to a scalar")
def test_dispatch_rules():
    """auto -> compiled on CPU; torch -> reference; a camera that requires grad -> reference
    (also with backend='cpp'), and it then gets its gradient; render_dpges passes its backend."""
    means, quats, scales, V, K = surfel_scene(0, F64)
    gm, gq, gs, go, gV, gK = gaussian_scene(0, F64)
    assert _is_compiled(project_surfels(*_leaves((means, quats, scales)), V, K, W, H).transmats)
    assert _is_compiled(project_gaussians(*_leaves((gm, gq, gs, go)), gV, gK, W, H).conics)
    assert not _is_compiled(project_surfels(*_leaves((means, quats, scales)), V, K, W, H, backend="torch").transmats)
    Vg = V.clone().requires_grad_(True)
    p = project_surfels(*_leaves((means, quats, scales)), Vg, K, W, H, backend="cpp")
    assert not _is_compiled(p.transmats)
    p.means2d.sum().backward()
    assert Vg.grad is not None and Vg.grad.abs().sum() > 0
    Kg = gK.clone().requires_grad_(True)
    p = project_gaussians(*_leaves((gm, gq, gs, go)), gV, Kg, W, H, backend="cpp")
    assert not _is_compiled(p.conics)
    p.conics.sum().backward()
    assert Kg.grad is not None
    # no grad at all: still the compiled kernel, same outputs
    with torch.no_grad():
        a = project_gaussians(gm, gq, gs, go, gV, gK, W, H, backend="cpp")
        b = project_gaussians(gm, gq, gs, go, gV, gK, W, H, backend="torch")
    assert torch.equal(a.radii, b.radii) and torch.allclose(a.conics, b.conics, rtol=1e-12, atol=0)
    # render_dpges
    n = means.shape[0]
    sp = SurfelParams(means=means, quats=quats, scales=scales, sh=torch.zeros(n, 1, 3, dtype=F64),
                      eps=torch.full((n,), 0.02, dtype=F64))
    m = gm.shape[0]
    gp = GaussianParams(means=_leaves([gm])[0], quats=gq, scales=gs, opacities=go, sh=torch.zeros(m, 1, 3, dtype=F64))
    bg = torch.zeros(3, dtype=F64)
    for be, compiled in (("torch", False), ("cpp", True)):
        out = render_dpges(sp, gp, V, K, W, H, bg, RenderOptions(backend=be))
        assert _is_compiled(out.gaussian_proj.conics) == compiled


def test_compiled_projection_is_thread_independent():
    V, K = random_camera(64, 48, seed=5)
    s = random_surfels(6000, V, K, 64, 48, seed=5, max_tilt_deg=85.0, dtype=F32)
    g = random_gaussians(6000, V, K, 64, 48, seed=5, dtype=F32)
    V, K = V.to(F32), K.to(F32)
    old = torch.get_num_threads()
    res = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            ls = _leaves((s.means, s.quats, s.scales))
            sp = project_surfels(*ls, V, K, 64, 48, backend="cpp")
            lg = _leaves((g.means, g.quats, g.scales, g.opacities))
            gp = project_gaussians(*lg, V, K, 64, 48, backend="cpp")
            res.append([getattr(sp, n) for n in SURF_OUT + ("radii", "valid")] + _grads(sp, ls, SURF_OUT, 0)
                       + [getattr(gp, n) for n in GAUSS_OUT + ("radii", "valid")] + _grads(gp, lg, GAUSS_OUT, 0))
    finally:
        torch.set_num_threads(old)
    for a, b in zip(*res):
        assert torch.equal(a, b)
