"""The page's parsers (dpges/web/static/formats.js) under Node: a model.ply packs to the same
rows as dpges/scene/pack.py, a model.dpweb streams its blocks unchanged, and bad files give
FormatError messages. Skipped where no `node` is installed."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import plyfile
import pytest
import torch

from dpges.scene.pack import pack_gaussians, pack_surfels
from dpges.scene.params import GaussianSet, Model, SurfelSet
from dpges.scene.ply import load_ply, save_ply
from dpges.scene.settings import RenderSettings

NODE = shutil.which("node")
SCRIPT = Path(__file__).parent / "js" / "parse_model.mjs"
pytestmark = pytest.mark.skipif(NODE is None, reason="node is not installed")


def parse(path: Path, piece: int = 4099) -> dict:
    r = subprocess.run([NODE, str(SCRIPT), str(path), str(piece)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def rows(out: dict, set_: str, vec4s: int) -> np.ndarray:
    parts = sorted(out["rows"][set_], key=lambda p: p["start"])
    if not parts:
        return np.zeros((0, 4 * vec4s))
    a = np.concatenate([np.asarray(p["a"], np.float64).reshape(p["count"], 4) for p in parts])
    b = []
    for p in parts:
        v = np.asarray(p["b"], np.float64 if not p["half"] else np.uint16)
        if p["half"]:
            v = v.astype(np.uint16).view(np.float16).astype(np.float64)
        b.append(v.reshape(p["count"], 4 * (vec4s - 1)))
    return np.concatenate([a, np.concatenate(b)], 1)


def _model(ns, ng, deg, lobes, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = SurfelSet.empty(ns, sh_degree=deg, sb_lobes=lobes)
    s.means, s.quats = torch.randn(ns, 3, generator=g), torch.randn(ns, 4, generator=g)
    s.log_scales = torch.randn(ns, 2, generator=g) * 0.3 - 3
    s.sh = torch.randn(*s.sh.shape, generator=g)
    s.eps = torch.rand(ns, generator=g) * 0.05 + 0.001
    G = GaussianSet.empty(ng, sh_degree=deg, sb_lobes=lobes, opacity_activation="linear")
    G.means, G.quats = torch.randn(ng, 3, generator=g), torch.randn(ng, 4, generator=g)
    G.log_scales = torch.randn(ng, 3, generator=g) * 0.3 - 4
    G.opacity_raw = torch.rand(ng, generator=g) * 1.5 - 0.2
    G.sh = torch.randn(*G.sh.shape, generator=g)
    if lobes:
        s.sb = torch.randn(ns, lobes, 6, generator=g)
        G.sb = torch.randn(ng, lobes, 6, generator=g)
    return Model(G, s, RenderSettings(num_layers=2, rim_weight=20.0, background=(1.0, 1.0, 1.0)))


@pytest.mark.parametrize("deg,lobes,kind", [(0, 2, True), (3, 0, True), (1, 4, False), (2, 2, True)])
def test_ply_rows_match_python_packing(tmp_path, deg, lobes, kind):
    m = _model(40, 300, deg, lobes)
    save_ply(tmp_path / "m.ply", m, gaussian_kind_flag=kind)
    back = load_ply(tmp_path / "m.ply")
    out = parse(tmp_path / "m.ply")
    assert out["error"] is None, out["error"]
    h = out["header"]
    assert h["settings"]["num_layers"] == 2 and h["settings"]["rim_weight"] == 20.0
    assert h["settings"]["background"] == [1.0, 1.0, 1.0]
    for name, py in (("surfels", pack_surfels(back.surfels)), ("gaussians", pack_gaussians(back.gaussians))):
        assert h[name]["vec4s"] == py.vec4s and h[name]["sh_degree"] == py.sh_degree
        js = rows(out, name, py.vec4s)
        assert js.shape == py.data.shape, name
        np.testing.assert_allclose(js, py.data, rtol=2e-5, atol=2e-6, err_msg=name)
    assert out["done"]["skipped"] == 0


def test_dpweb_blocks_stream_unchanged(tmp_path):
    from dpges.web.format import read_dpweb, write_dpweb

    m = _model(25, 500, 0, 2)
    ps, pg = pack_surfels(m.surfels), pack_gaussians(m.gaussians)
    write_dpweb(tmp_path / "m.dpweb", ps, pg, m.settings, bounds=(np.zeros(3), 3.0), chunk=64)
    _, s2, g2 = read_dpweb(tmp_path / "m.dpweb")
    out = parse(tmp_path / "m.dpweb", piece=777)
    assert out["error"] is None, out["error"]
    np.testing.assert_array_equal(rows(out, "surfels", ps.vec4s), s2.data)
    np.testing.assert_array_equal(rows(out, "gaussians", pg.vec4s), g2.data)
    starts = [p["start"] for p in out["rows"]["gaussians"]]
    assert starts == list(range(0, 500, 64))  # chunk by chunk, in order


def test_nan_rows_skipped_and_bad_files_named(tmp_path):
    m = _model(5, 20, 0, 0)
    save_ply(tmp_path / "m.ply", m)
    ply = plyfile.PlyData.read(str(tmp_path / "m.ply"))
    v = ply["vertex"].data.copy()
    v["y"][3] = float("nan")
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=False, byte_order="<",
                    comments=list(ply.comments)).write(str(tmp_path / "nan.ply"))
    out = parse(tmp_path / "nan.ply")
    assert out["error"] is None and out["done"]["skipped"] == 1
    assert sum(p["count"] for p in out["rows"]["gaussians"]) == 19
    raw = (tmp_path / "m.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[: len(raw) - 50])
    assert "truncated" in parse(tmp_path / "cut.ply")["error"]
    (tmp_path / "junk.ply").write_bytes(b"GIF89a not a model at all")
    assert "neither a PLY" in parse(tmp_path / "junk.ply")["error"]
    m.settings = RenderSettings()
    save_ply(tmp_path / "ascii_src.ply", m)
    a = plyfile.PlyData.read(str(tmp_path / "ascii_src.ply"))
    a.text = True
    a.write(str(tmp_path / "ascii.ply"))
    assert "binary little-endian" in parse(tmp_path / "ascii.ply")["error"]
