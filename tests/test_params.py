"""dpges.scene.params: activations, rotation helper, set operations, validation."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dpges.scene import (
    RGB2SH,
    SH2RGB,
    SH_C0,
    GaussianSet,
    Model,
    SceneError,
    SurfelSet,
    num_sh_coeffs,
    quat_to_rotmat,
    sh_degree_from_coeffs,
)


def random_gaussians(n, sh_degree=3, sb_lobes=0, seed=0, activation="sigmoid"):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen)  # noqa: E731
    return GaussianSet(
        means=r(n, 3), quats=r(n, 4), log_scales=r(n, 3) - 3, opacity_raw=r(n),
        sh=r(n, num_sh_coeffs(sh_degree), 3), sb=r(n, sb_lobes, 6) if sb_lobes else None,
        opacity_activation=activation,
    )


def random_surfels(n, sh_degree=3, sb_lobes=0, seed=1):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen)  # noqa: E731
    return SurfelSet(
        means=r(n, 3), quats=r(n, 4), log_scales=r(n, 2) - 3,
        sh=r(n, num_sh_coeffs(sh_degree), 3), sb=r(n, sb_lobes, 6) if sb_lobes else None,
        eps=torch.rand(n, generator=gen) * 0.1,
    )


# ---- helpers -----------------------------------------------------------------------


def test_sh_constants_and_conversions():
    assert SH_C0 == pytest.approx(1.0 / (2.0 * math.sqrt(math.pi)), rel=1e-15)
    rgb = torch.tensor([0.0, 0.25, 0.5, 1.0])
    sh = RGB2SH(rgb)
    assert sh[2] == 0  # mid-grey is DC 0 in the 3DGS convention
    assert torch.allclose(SH2RGB(sh), rgb, atol=1e-7)
    assert float(RGB2SH(1.0)) == pytest.approx(0.5 / SH_C0)


def test_sh_degree_from_coeffs():
    assert [sh_degree_from_coeffs(n) for n in (1, 4, 9, 16)] == [0, 1, 2, 3]
    for bad in (0, 2, 5, 25):
        with pytest.raises(SceneError):
            sh_degree_from_coeffs(bad)


def test_quat_to_rotmat_matches_scipy_and_normalises():
    q = torch.randn(64, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    r = quat_to_rotmat(q)
    # scipy's quaternions are scalar-last (x, y, z, w).
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()
    np.testing.assert_allclose(r.numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(q * 7.5).numpy(), ref, atol=1e-12)
    eye = r @ r.transpose(-1, -2)
    assert torch.allclose(eye, torch.eye(3, dtype=torch.float64).expand_as(eye), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(64, dtype=torch.float64), atol=1e-12)


def test_quat_to_rotmat_gradients():
    q = torch.randn(5, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(quat_to_rotmat, (q,))


def test_surfel_normals_and_tangents():
    # 90 degrees about +x: local z -> world -y, local y -> world +z.
    half = math.pi / 4
    q = torch.tensor([[math.cos(half), math.sin(half), 0.0, 0.0]])
    s = SurfelSet(means=torch.zeros(1, 3), quats=q * 3, log_scales=torch.log(torch.tensor([[2.0, 0.5]])),
                  sh=torch.zeros(1, 1, 3))
    assert torch.allclose(s.normals(), torch.tensor([[0.0, -1.0, 0.0]]), atol=1e-6)
    tu, tv = s.tangent_axes()
    assert torch.allclose(tu, torch.tensor([[2.0, 0.0, 0.0]]), atol=1e-6)
    assert torch.allclose(tv, torch.tensor([[0.0, 0.0, 0.5]]), atol=1e-6)
    assert torch.equal(s.eps, torch.zeros(1))  # margin not computed yet


# ---- activations ---------------------------------------------------------------------


def test_activations():
    g = random_gaussians(10)
    assert torch.allclose(g.scales(), torch.exp(g.log_scales))
    assert torch.allclose(g.rotations().norm(dim=-1), torch.ones(10))
    assert torch.allclose(g.opacities(), torch.sigmoid(g.opacity_raw))
    g.opacity_activation = "linear"
    assert torch.equal(g.opacities(), g.opacity_raw.clamp_min(0))
    assert (g.opacities() >= 0).all() and (g.opacity_raw < 0).any()
    g.opacity_activation = "softplus"
    with pytest.raises(SceneError, match="opacity_activation"):
        g.opacities()


def test_switch_to_linear_opacity():
    g = random_gaussians(20)
    g.opacity_raw.requires_grad_(True)
    before = g.opacities().detach().clone()
    out = g.switch_to_linear_opacity()
    assert out is g and g.opacity_activation == "linear"
    assert torch.equal(g.opacity_raw.detach(), before)
    assert torch.equal(g.opacities().detach(), before)
    assert g.opacity_raw.is_leaf and g.opacity_raw.requires_grad
    raw = g.opacity_raw
    g.switch_to_linear_opacity()  # idempotent
    assert g.opacity_raw is raw


def test_colour_mode_and_counts():
    assert random_gaussians(3).colour_mode == "sh"
    g = random_gaussians(3, sh_degree=0, sb_lobes=2)
    assert g.colour_mode == "sb" and g.sb_lobes == 2 and g.sh_degree == 0 and len(g) == 3


# ---- structural operations -----------------------------------------------------------


def test_index_mask_indices_slice():
    g = random_gaussians(6, sb_lobes=2)
    mask = torch.tensor([True, False, True, False, False, True])
    sub = g.index(mask)
    assert len(sub) == 3 and torch.equal(sub.sb, g.sb[mask]) and torch.equal(sub.opacity_raw, g.opacity_raw[mask])
    sub = g.index(torch.tensor([5, 0]))
    assert torch.equal(sub.means, g.means[[5, 0]]) and sub.opacity_activation == g.opacity_activation
    assert len(g.index([])) == 0
    assert torch.equal(g.index(slice(1, 3)).sh, g.sh[1:3])
    s = random_surfels(4)
    assert torch.equal(s.index(torch.tensor([3, 1])).eps, s.eps[[3, 1]])
    with pytest.raises(SceneError, match="mask has shape"):
        g.index(torch.ones(5, dtype=torch.bool))
    with pytest.raises(SceneError, match="out of range"):
        g.index(torch.tensor([6]))
    with pytest.raises(SceneError, match="bool mask or integer"):
        g.index(torch.tensor([0.5]))


def test_cat():
    a, b = random_gaussians(3, sb_lobes=2, seed=1), random_gaussians(4, sb_lobes=2, seed=2)
    c = a.cat(b)
    assert len(c) == 7
    assert torch.equal(c.sb[3:], b.sb) and torch.equal(c.quats[:3], a.quats)
    s = random_surfels(2).cat(random_surfels(5, seed=9))
    assert len(s) == 7 and s.eps.shape == (7,)
    with pytest.raises(SceneError, match="sh degree"):
        a.cat(random_gaussians(2, sh_degree=1, sb_lobes=2))
    with pytest.raises(SceneError, match="lobe"):
        a.cat(random_gaussians(2))
    with pytest.raises(SceneError, match="activation"):
        a.cat(random_gaussians(2, sb_lobes=2, activation="linear"))
    with pytest.raises(SceneError, match="cannot concatenate"):
        random_surfels(2).cat(a)
    with pytest.raises(SceneError, match="dtype"):
        a.cat(b.to(torch.float64))


def test_tensors_from_tensors_round_trip():
    g = random_gaussians(5, sb_lobes=2, activation="linear")
    d = g.tensors()
    assert set(d) == {"means", "quats", "log_scales", "opacity_raw", "sh", "sb"}
    g2 = GaussianSet.from_tensors(d, opacity_activation="linear")
    for k, v in d.items():
        assert getattr(g2, k) is v
    s = random_surfels(4)
    assert "eps" not in s.tensors()  # the margin is computed, not optimised
    s2 = SurfelSet.from_tensors(s.tensors(), eps=s.eps)
    assert torch.equal(s2.eps, s.eps) and s2.sb is None


def test_from_tensors_split_sh_keeps_gradients():
    g = random_gaussians(4)
    dc = g.sh[:, :1].clone().requires_grad_(True)
    rest = g.sh[:, 1:].clone().requires_grad_(True)
    d = {k: v for k, v in g.tensors().items() if k != "sh"}
    g2 = GaussianSet.from_tensors({**d, "sh_dc": dc, "sh_rest": rest})
    assert torch.equal(g2.sh, g.sh) and g2.sh_degree == 3
    g2.sh.sum().backward()
    assert torch.equal(dc.grad, torch.ones_like(dc)) and torch.equal(rest.grad, torch.ones_like(rest))
    with pytest.raises(SceneError, match="missing"):
        GaussianSet.from_tensors({"means": g.means})


def test_to_and_detach():
    g = random_gaussians(3, sb_lobes=1)
    g.means.requires_grad_(True)
    g64 = g.to(torch.float64)
    assert all(t.dtype == torch.float64 for t in g64.tensors().values())
    assert not g.detach().means.requires_grad
    s64 = random_surfels(3).to(dtype=torch.float64)
    assert s64.eps.dtype == torch.float64
    s64.validate()


def test_empty():
    g = GaussianSet.empty()
    assert len(g) == 0 and g.sh.shape == (0, 16, 3) and g.sb is None
    g.validate()
    g = GaussianSet.empty(4, sh_degree=1, sb_lobes=2)
    assert g.sh.shape == (4, 4, 3) and g.sb.shape == (4, 2, 6)
    assert torch.equal(g.opacities(), torch.full((4,), 0.5))
    assert torch.equal(g.rotmats(), torch.eye(3).expand(4, 3, 3))
    s = SurfelSet.empty(2, sh_degree=0)
    assert s.log_scales.shape == (2, 2) and s.eps.shape == (2,)
    s.validate()


# ---- validation ----------------------------------------------------------------------


def test_validate_accepts_good_sets():
    random_gaussians(8, sb_lobes=2).validate()
    random_surfels(8, sb_lobes=2).validate()


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("means", torch.zeros(8, 2), r"gaussians\.means"),
        ("quats", torch.zeros(7, 4) + 1, r"gaussians\.quats: shape"),
        ("log_scales", torch.zeros(8, 2), r"gaussians\.log_scales"),
        ("opacity_raw", torch.zeros(8, 1), r"gaussians\.opacity_raw"),
        ("sh", torch.zeros(8, 5, 3), r"gaussians\.sh"),
        ("sh", torch.zeros(8, 16, 4), r"gaussians\.sh"),
        ("sb", torch.zeros(8, 0, 6), r"gaussians\.sb"),
        ("sb", torch.zeros(8, 2, 5), r"gaussians\.sb"),
        ("opacity_activation", "relu", r"opacity_activation"),
        ("means", torch.zeros(8, 3, dtype=torch.float64), r"gaussians\.quats: torch\.float32"),
        ("opacity_raw", torch.zeros(8, dtype=torch.int64), r"opacity_raw: dtype torch\.int64"),
    ],
)
def test_validate_names_the_field(field, value, match):
    g = random_gaussians(8)
    setattr(g, field, value)
    with pytest.raises(SceneError, match=match):
        g.validate()


def test_validate_non_finite_and_zero_quaternion():
    g = random_gaussians(8)
    g.sh[5, 3, 1] = float("nan")
    with pytest.raises(SceneError, match=r"gaussians\.sh: non-finite .* row 5"):
        g.validate()
    g = random_gaussians(8)
    g.opacity_raw[2] = float("inf")
    with pytest.raises(SceneError, match=r"opacity_raw: non-finite .* row 2"):
        g.validate()
    g = random_gaussians(8)
    g.quats[4] = 0
    with pytest.raises(SceneError, match=r"quats: zero quaternion in row 4"):
        g.validate()


def test_validate_surfel_fields():
    s = random_surfels(6)
    s.log_scales = torch.zeros(6, 3)
    with pytest.raises(SceneError, match=r"surfels\.log_scales"):
        s.validate()
    s = random_surfels(6)
    s.eps[3] = -0.01
    with pytest.raises(SceneError, match=r"surfels\.eps: negative .* row 3"):
        s.validate()
    s = random_surfels(6)
    s.eps = torch.zeros(5)
    with pytest.raises(SceneError, match=r"surfels\.eps: shape"):
        s.validate()
    s = random_surfels(6)
    s.eps[0] = float("nan")
    with pytest.raises(SceneError, match=r"surfels\.eps: non-finite"):
        s.validate()


def test_model_counts_and_storage():
    m = Model(random_gaussians(10, sh_degree=0, sb_lobes=2), random_surfels(3, sb_lobes=2))
    assert (m.num_gaussians, m.num_surfels, m.num_primitives) == (10, 3, 13)
    assert m.row_nbytes() == 4 * (59 + 12) + 1
    assert m.storage_bytes(kind_flag=False) == 13 * 4 * 71
    m.validate()
    assert Model().num_primitives == 0
    bad = Model(random_gaussians(2), random_surfels(2))
    bad.surfels.means[1, 0] = float("nan")
    with pytest.raises(SceneError, match=r"surfels\.means"):
        bad.validate()
