"""dpges.scene.ply: model.ply round trips, GES / 3DGS files, corrupt files.

``python tests/test_ply.py`` regenerates ``tests/fixtures/ges_sorted_ascii.ply`` (a tiny file in
GES's exact attribute layout, ASCII so the layout can be read by eye).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import numpy.lib.recfunctions  # noqa: F401  (drop())
import plyfile
import pytest
import torch

if __name__ == "__main__":  # run as a script from anywhere: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dpges.scene import GaussianSet, Model, SceneError, SurfelSet, load_ply, num_sh_coeffs, save_ply

FIXTURES = Path(__file__).parent / "fixtures"
GES_ASCII = FIXTURES / "ges_sorted_ascii.ply"


# --------------------------------------------------------------------------------------
# hand-made GES files: recognisable values per (row, field)
# --------------------------------------------------------------------------------------
# Every value is exactly representable in float32, so reads can be compared with ==.


def v_xyz(r, i):
    return 10.0 * r + i + 1


def v_sh(r, coef, ch):
    """SH coefficient `coef` (0 = DC) of channel `ch` in row r: 1000 r + 100 (ch+1) + coef."""
    return 1000.0 * r + 100.0 * (ch + 1) + coef


def v_scale(r, i):
    return -(r + 1) - 0.25 * i


def v_rot(r, i):
    return (r + 1.0, 0.5, -0.25, 0.125)[i]


GES_EPS = {2: 0.125, 3: 0.375, 4: 2.5}  # surfel rows -> depth margin
GES_OPAC = {0: 0.75, 1: 3.5}  # Gaussian rows -> linear opacity (GES joint stage allows > 1)


def ges_property_names(n_rest=45):
    return (["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def ges_rows(n_rows=5, sh_degree=3, order=None):
    """Structured array laid out exactly like YessionCC/GES save_ply: all float, f_rest channel-major."""
    m = num_sh_coeffs(sh_degree) - 1
    rows = np.zeros(n_rows, dtype=[(nm, "f4") for nm in ges_property_names(3 * m)])
    for r in range(n_rows):
        for i, ax in enumerate("xyz"):
            rows[ax][r] = v_xyz(r, i)
        for c in range(3):
            rows[f"f_dc_{c}"][r] = v_sh(r, 0, c)
            for j in range(m):
                rows[f"f_rest_{c * m + j}"][r] = v_sh(r, j + 1, c)
        rows["opacity"][r] = GES_OPAC[r] if r in GES_OPAC else 1000.0 + GES_EPS[r]
        for i in range(3):
            rows[f"scale_{i}"][r] = v_scale(r, i)
        for i in range(4):
            rows[f"rot_{i}"][r] = v_rot(r, i)
    return rows if order is None else rows[order]


def drop(rows, *names):
    """Copy of a structured array without the given properties (packed, as plyfile needs)."""
    keep = [nm for nm in rows.dtype.names if nm not in names]
    return np.lib.recfunctions.repack_fields(rows[keep])


def write_ges(path, rows, text=False):
    plyfile.PlyData([plyfile.PlyElement.describe(rows, "vertex")], text=text, byte_order="<").write(str(path))
    return path


def check_ges_model(m, sh_degree=3, gauss_rows=(0, 1), surfel_rows=(2, 3, 4)):
    """Every field of a model read from ges_rows() landed in the right place."""
    g, s = m.gaussians, m.surfels
    assert (len(g), len(s)) == (len(gauss_rows), len(surfel_rows))
    assert g.opacity_activation == "linear" and g.sb is None and s.sb is None
    assert g.sh_degree == s.sh_degree == sh_degree
    for prims, rows in ((g, gauss_rows), (s, surfel_rows)):
        nc = num_sh_coeffs(sh_degree)
        for k, r in enumerate(rows):
            assert prims.means[k].tolist() == [v_xyz(r, i) for i in range(3)]
            assert prims.quats[k].tolist() == [v_rot(r, i) for i in range(4)]
            assert prims.sh[k].tolist() == [[v_sh(r, coef, ch) for ch in range(3)] for coef in range(nc)]
            n_sc = 3 if prims is g else 2
            assert prims.log_scales[k].tolist() == [np.float32(v_scale(r, i)) for i in range(n_sc)]
    assert g.opacity_raw.tolist() == [GES_OPAC[r] for r in gauss_rows]
    assert s.eps.tolist() == [GES_EPS[r] for r in surfel_rows]


# --------------------------------------------------------------------------------------
# random dpges models
# --------------------------------------------------------------------------------------


def random_model(n_g=40, n_s=12, g_deg=3, s_deg=3, g_lobes=2, s_lobes=2, activation="linear", seed=0):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *sh: torch.randn(*sh, generator=gen)  # noqa: E731
    g = GaussianSet(means=r(n_g, 3), quats=r(n_g, 4), log_scales=r(n_g, 3) - 4, opacity_raw=r(n_g),
                    sh=r(n_g, num_sh_coeffs(g_deg), 3), sb=r(n_g, g_lobes, 6) if g_lobes else None,
                    opacity_activation=activation)
    s = SurfelSet(means=r(n_s, 3), quats=r(n_s, 4), log_scales=r(n_s, 2) - 3,
                  sh=r(n_s, num_sh_coeffs(s_deg), 3), sb=r(n_s, s_lobes, 6) if s_lobes else None,
                  eps=0.01 + torch.rand(n_s, generator=gen) * 0.2)
    return Model(g, s)


def stored_eps(eps):
    """What float32(1000 + eps) gives back: the only lossy field."""
    return torch.from_numpy((eps.double().numpy() + 1000.0).astype(np.float32).astype(np.float64) - 1000.0).float()


def assert_sets_equal(a, b):
    for name in ("means", "quats", "log_scales", "sh"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert (a.sb is None) == (b.sb is None)
    if a.sb is not None:
        assert torch.equal(a.sb, b.sb)
    if isinstance(a, GaussianSet):
        assert torch.equal(a.opacities(), b.opacities())


# --------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------


def test_round_trip_sh3_sb2_bitwise(tmp_path):
    m = random_model()
    p = save_ply(tmp_path / "model.ply", m)
    m2 = load_ply(p)
    assert_sets_equal(m.gaussians, m2.gaussians)
    assert torch.equal(m.gaussians.opacity_raw, m2.gaussians.opacity_raw)
    assert_sets_equal(m.surfels, m2.surfels)
    # eps: float32(1000 + eps) - 1000 exactly, within half the float32 spacing at 1000.
    assert torch.equal(m2.surfels.eps, stored_eps(m.surfels.eps))
    assert (m2.surfels.eps - m.surfels.eps).abs().max() <= 2.0 ** -14 / 2
    assert not torch.equal(m2.surfels.eps, m.surfels.eps)  # random eps is not representable
    assert [t.dtype for t in m2.gaussians.tensors().values()] == [torch.float32] * 6


def test_round_trip_sigmoid_gaussians_become_linear(tmp_path):
    m = random_model(activation="sigmoid", g_lobes=0, s_lobes=0)
    m2 = load_ply(save_ply(tmp_path / "m.ply", m))
    assert m2.gaussians.opacity_activation == "linear"
    assert torch.equal(m2.gaussians.opacities(), torch.sigmoid(m.gaussians.opacity_raw))
    assert m2.gaussians.sb is None and m2.surfels.sb is None


def test_round_trip_mixed_degrees_and_lobes_without_kind(tmp_path):
    # Gaussians SH-1 no SB, surfels SB-only colour (SH-0 + 3 lobes): the header comment trims padding.
    m = random_model(g_deg=1, s_deg=0, g_lobes=0, s_lobes=3)
    p = save_ply(tmp_path / "m.ply", m, gaussian_kind_flag=False)
    names = [pr.name for pr in plyfile.PlyData.read(str(p))["vertex"].properties]
    assert "kind" not in names and names[-1] == "sb_params_17"
    m2 = load_ply(p)
    assert m2.gaussians.sh_degree == 1 and m2.surfels.sh_degree == 0
    assert m2.gaussians.sb is None and m2.surfels.sb_lobes == 3
    assert_sets_equal(m.gaussians, m2.gaussians)
    assert_sets_equal(m.surfels, m2.surfels)


@pytest.mark.parametrize("n_g,n_s", [(0, 0), (5, 0), (0, 4)])
def test_round_trip_empty_and_single_kind(tmp_path, n_g, n_s):
    m = random_model(n_g=n_g, n_s=n_s)
    m2 = load_ply(save_ply(tmp_path / "m.ply", m))
    assert (len(m2.gaussians), len(m2.surfels)) == (n_g, n_s)
    assert m2.gaussians.sh_degree == 3 and m2.gaussians.sb_lobes == 2
    assert_sets_equal(m.gaussians, m2.gaussians)
    assert_sets_equal(m.surfels, m2.surfels)


def test_default_empty_model_round_trips(tmp_path):
    m2 = load_ply(save_ply(tmp_path / "e.ply", Model()))
    assert m2.num_primitives == 0 and m2.gaussians.sb is None


# --------------------------------------------------------------------------------------
# the file itself
# --------------------------------------------------------------------------------------


def test_written_layout(tmp_path):
    m = random_model(n_g=7, n_s=5, g_deg=2, s_deg=3, g_lobes=2, s_lobes=2)
    p = save_ply(tmp_path / "m.ply", m)
    raw = p.read_bytes()
    assert raw.startswith(b"ply\nformat binary_little_endian 1.0\n")
    ply = plyfile.PlyData.read(str(p))
    assert [el.name for el in ply.elements] == ["vertex"]
    v = ply["vertex"]
    names = [pr.name for pr in v.properties]
    assert names == ges_property_names(45) + [f"sb_params_{i}" for i in range(12)] + ["kind"]
    assert {pr.val_dtype for pr in v.properties[:-1]} == {"f4"} and v.properties[-1].val_dtype == "u1"
    assert any(c.startswith("dpges ") for c in ply.comments)
    d, g, s = v.data, m.gaussians, m.surfels
    assert d["kind"].tolist() == [0] * 7 + [1] * 5  # Gaussians first
    # f_rest channel-major with per-channel stride 15, zero above degree 2 for the Gaussians.
    for c in range(3):
        for j in range(15):
            col = d[f"f_rest_{c * 15 + j}"]
            expect_g = g.sh[:, j + 1, c].numpy() if j + 1 < 9 else np.zeros(7, np.float32)
            np.testing.assert_array_equal(col[:7], expect_g)
            np.testing.assert_array_equal(col[7:], s.sh[:, j + 1, c].numpy())
    for p_ in range(6):
        for k in range(2):
            np.testing.assert_array_equal(d[f"sb_params_{p_ * 2 + k}"][:7], g.sb[:, k, p_].numpy())
    np.testing.assert_array_equal(d["opacity"][:7], g.opacity_raw.numpy())
    np.testing.assert_array_equal(d["opacity"][7:], (s.eps.double().numpy() + 1000).astype(np.float32))
    # Surfel scale_2 is GES's pad: log(0.1 * mean(s_u, s_v)).
    pad = np.log(0.1 * np.exp(s.log_scales.double().numpy()).mean(axis=1))
    np.testing.assert_allclose(d["scale_2"][7:], pad, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(d["rot_0"][:7], g.quats[:, 0].numpy())
    # storage estimate = data section size
    header = raw.index(b"end_header\n") + len(b"end_header\n")
    assert len(raw) - header == m.storage_bytes()


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "model.ply"
    save_ply(p, random_model(n_g=3, n_s=2, seed=1))
    first = p.read_bytes()
    save_ply(p, random_model(n_g=4, n_s=2, seed=2))
    assert p.read_bytes() != first and len(load_ply(p).gaussians) == 4
    bad = random_model(n_g=3, n_s=2)
    bad.gaussians.means[0, 0] = float("nan")
    with pytest.raises(SceneError, match=r"model\.ply.*gaussians\.means: non-finite"):
        save_ply(p, bad)
    assert len(load_ply(p).gaussians) == 4  # old file intact
    assert sorted(os.listdir(p.parent)) == ["model.ply"]
    # Permissions are those of a plainly created file (the umask applies), not mkstemp's 0600.
    plain = p.parent / "plain"
    plain.write_bytes(b"")
    assert (p.stat().st_mode & 0o777) == (plain.stat().st_mode & 0o777)


def test_float64_model_is_written_as_float32(tmp_path):
    m = random_model(n_g=6, n_s=3, seed=4)
    m2 = load_ply(save_ply(tmp_path / "m.ply", m.to(torch.float64)))
    assert m2.gaussians.means.dtype == torch.float32
    assert_sets_equal(m.gaussians, m2.gaussians)  # float32 -> float64 -> float32 is exact
    assert_sets_equal(m.surfels, m2.surfels)


def test_gaussian_opacity_over_1000(tmp_path):
    m = random_model(n_g=3, n_s=2)
    m.gaussians.opacity_raw[1] = 1500.0
    with pytest.raises(SceneError, match="reserves for surfels"):
        save_ply(tmp_path / "a.ply", m, gaussian_kind_flag=False)
    with pytest.warns(UserWarning, match="reserves for surfels"):
        p = save_ply(tmp_path / "b.ply", m)
    m2 = load_ply(p)  # the kind column keeps it a Gaussian
    assert len(m2.gaussians) == 3 and float(m2.gaussians.opacity_raw[1]) == 1500.0


def test_zero_eps_warns_but_round_trips(tmp_path):
    m = random_model(n_g=2, n_s=3)
    m.surfels.eps[1] = 0.0
    with pytest.warns(UserWarning, match="eps ~ 0"):
        p = save_ply(tmp_path / "m.ply", m, gaussian_kind_flag=False)
    m2 = load_ply(p)
    assert len(m2.surfels) == 3 and float(m2.surfels.eps[1]) == 0.0


# --------------------------------------------------------------------------------------
# GES and 3DGS files
# --------------------------------------------------------------------------------------


def test_committed_ges_ascii_fixture():
    assert GES_ASCII.is_file(), "run `python tests/test_ply.py` to regenerate the fixture"
    check_ges_model(load_ply(GES_ASCII))


def test_ges_binary_file_any_row_order(tmp_path):
    order = [3, 0, 4, 2, 1]  # surfels and Gaussians interleaved; the split must use values only
    p = write_ges(tmp_path / "ges.ply", ges_rows(order=order))
    m = load_ply(p)
    check_ges_model(m, gauss_rows=(0, 1), surfel_rows=(3, 4, 2))
    # Binary and ASCII readers agree.
    m_txt = load_ply(write_ges(tmp_path / "ges_txt.ply", ges_rows(order=order), text=True))
    assert torch.equal(m_txt.surfels.sh, m.surfels.sh) and torch.equal(m_txt.gaussians.quats, m.gaussians.quats)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_degree_inference_from_f_rest_count(tmp_path, degree):
    p = write_ges(tmp_path / f"d{degree}.ply", ges_rows(sh_degree=degree))
    n_rest = len([pr for pr in plyfile.PlyData.read(str(p))["vertex"].properties if pr.name.startswith("f_rest")])
    assert n_rest == (0, 9, 24, 45)[degree]
    check_ges_model(load_ply(p), sh_degree=degree)


def test_zero_padding_kept_without_comment(tmp_path):
    rows = ges_rows(sh_degree=3)
    for c in range(3):
        for j in range(3, 15):  # zero every coefficient above degree 1
            rows[f"f_rest_{c * 15 + j}"] = 0
    m = load_ply(write_ges(tmp_path / "z.ply", rows))
    # A GES file has no dpges comment, so nothing says the true degree is lower: keep all 16.
    assert m.gaussians.sh_degree == 3 and m.surfels.sh_degree == 3
    assert m.gaussians.sh[:, 4:].abs().sum() == 0 and m.gaussians.sh[:, 1:4].abs().min() > 0


def test_bad_f_rest_count_and_gap(tmp_path):
    rows = ges_rows(sh_degree=1)  # 9 f_rest
    with pytest.raises(SceneError, match="6 f_rest properties"):
        load_ply(write_ges(tmp_path / "a.ply", drop(rows, "f_rest_8", "f_rest_7", "f_rest_6")))
    with pytest.raises(SceneError, match=r"not numbered .*f_rest_4"):
        load_ply(write_ges(tmp_path / "b.ply", drop(rows, "f_rest_4")))


def test_plain_3dgs_file(tmp_path):
    n = 6
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)] \
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    rows = np.zeros(n, dtype=[(nm, "f4") for nm in names])
    rng = np.random.default_rng(0)
    for nm in names:
        rows[nm] = rng.standard_normal(n).astype(np.float32)
    for nm in ("nx", "ny", "nz"):
        rows[nm] = 0
    p = write_ges(tmp_path / "3dgs.ply", rows)
    m = load_ply(p)
    g = m.gaussians
    assert len(m.surfels) == 0 and g.opacity_activation == "sigmoid"
    np.testing.assert_array_equal(g.opacity_raw.numpy(), rows["opacity"])
    np.testing.assert_array_equal(g.opacities().numpy(), torch.sigmoid(torch.from_numpy(rows["opacity"])).numpy())
    np.testing.assert_array_equal(g.sh[:, 5, 2].numpy(), rows["f_rest_34"])  # coef 5, channel 2 -> 2*15+4
    assert load_ply(p, opacity="linear").gaussians.opacity_activation == "linear"


def test_load_sigmoid_mode_on_ges_file(tmp_path):
    m = load_ply(write_ges(tmp_path / "g.ply", ges_rows()), opacity="sigmoid")
    assert m.gaussians.opacity_activation == "sigmoid" and len(m.surfels) == 3
    with pytest.raises(SceneError, match="opacity must be"):
        load_ply(tmp_path / "g.ply", opacity="relu")


# --------------------------------------------------------------------------------------
# broken files
# --------------------------------------------------------------------------------------


def test_truncated_file(tmp_path):
    p = save_ply(tmp_path / "m.ply", random_model(n_g=10, n_s=4))
    raw = p.read_bytes()
    for cut in (1, 100, len(raw) - raw.index(b"end_header") - 5):
        (tmp_path / "t.ply").write_bytes(raw[:-cut])
        with pytest.raises(SceneError, match=r"t\.ply.*(corrupt or truncated)"):
            load_ply(tmp_path / "t.ply")
    (tmp_path / "h.ply").write_bytes(raw[: raw.index(b"end_header") - 3])
    with pytest.raises(SceneError, match=r"h\.ply"):
        load_ply(tmp_path / "h.ply")


@pytest.mark.parametrize("content", [b"", b"garbage\x00\x01\x02", b"ply\nformat bogus 1.0\nend_header\n",
                                     bytes(range(256)) * 8])
def test_garbage_files(tmp_path, content):
    p = tmp_path / "junk.ply"
    p.write_bytes(content)
    with pytest.raises(SceneError, match=r"junk\.ply"):
        load_ply(p)


def test_missing_file(tmp_path):
    with pytest.raises(SceneError, match=r"nope\.ply: no such file"):
        load_ply(tmp_path / "nope.ply")
    with pytest.raises(SceneError, match="no such file"):
        load_ply(tmp_path)  # a directory


@pytest.mark.parametrize("name", ["rot_2", "opacity", "f_dc_1", "x"])
def test_missing_property(tmp_path, name):
    p = write_ges(tmp_path / "m.ply", drop(ges_rows(), name))
    with pytest.raises(SceneError, match=rf"m\.ply: vertex element lacks property \['{name}'\]"):
        load_ply(p)


def test_missing_scale_2_with_gaussians(tmp_path):
    rows = drop(ges_rows(), "scale_2")
    with pytest.raises(SceneError, match="scale_2"):
        load_ply(write_ges(tmp_path / "m.ply", rows))
    # surfels only: scale_2 is not needed
    surf = rows[[2, 3, 4]]
    assert len(load_ply(write_ges(tmp_path / "s.ply", surf)).surfels) == 3


def test_wrong_element_name(tmp_path):
    rows = ges_rows()
    p = tmp_path / "m.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(rows, "gaussian")]).write(str(p))
    with pytest.raises(SceneError, match=r"no 'vertex' element \(found \['gaussian'\]\)"):
        load_ply(p)


@pytest.mark.parametrize("prop,row", [("f_rest_30", 3), ("rot_1", 0), ("opacity", 1), ("x", 4)])
def test_nan_in_file(tmp_path, prop, row):
    rows = ges_rows()
    rows[prop][row] = np.nan
    with pytest.raises(SceneError, match=rf"non-finite value \(nan\) in property '{prop}'"):
        load_ply(write_ges(tmp_path / "m.ply", rows))


def test_zero_quaternion_in_file(tmp_path):
    rows = ges_rows()
    for i in range(4):
        rows[f"rot_{i}"][1] = 0
    with pytest.raises(SceneError, match=r"m\.ply: gaussians\.quats: zero quaternion in row 1"):
        load_ply(write_ges(tmp_path / "m.ply", rows))


def test_bad_kind_and_inconsistent_comment(tmp_path):
    p = save_ply(tmp_path / "m.ply", random_model(n_g=3, n_s=2))
    ply = plyfile.PlyData.read(str(p))
    d = ply["vertex"].data.copy()
    d["kind"][0] = 7
    plyfile.PlyData([plyfile.PlyElement.describe(d, "vertex")], comments=ply.comments).write(str(tmp_path / "k.ply"))
    with pytest.raises(SceneError, match="'kind' must be 0"):
        load_ply(tmp_path / "k.ply")
    d["kind"][0] = 1  # now 2 Gaussians / 3 surfels, header says 3 / 2
    plyfile.PlyData([plyfile.PlyElement.describe(d, "vertex")], comments=ply.comments).write(str(tmp_path / "c.ply"))
    with pytest.raises(SceneError, match="header comments say 3 Gaussians"):
        load_ply(tmp_path / "c.ply")
    d["kind"][0] = 0
    d["f_rest_14"][1] = 1.0  # non-zero above the degree the header declares
    comments = [c.replace("gaussians 3 sh_degree 3", "gaussians 3 sh_degree 2") for c in ply.comments]
    plyfile.PlyData([plyfile.PlyElement.describe(d, "vertex")], comments=comments).write(str(tmp_path / "s.ply"))
    with pytest.raises(SceneError, match="SH degree 2, but f_rest coefficients above it are non-zero"):
        load_ply(tmp_path / "s.ply")


# --------------------------------------------------------------------------------------


if __name__ == "__main__":
    FIXTURES.mkdir(exist_ok=True)
    write_ges(GES_ASCII, ges_rows(), text=True)
    print(f"wrote {GES_ASCII} ({GES_ASCII.stat().st_size} bytes)")
