"""The web format (model.dpweb): exact layout round trip, the quantisation error, and the GL
render of the quantised rows against the full-precision one (>= 40 dB required)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dpges.scene.pack import PackedSet, pack_gaussians, pack_surfels
from dpges.scene.params import GaussianSet, SceneError, SurfelSet
from dpges.scene.settings import RenderSettings
from dpges.web.format import MAGIC, quantise, read_dpweb, write_dpweb


def _packed(ns, ng, seed=0, sh_degree=0, lobes=2):
    g = torch.Generator().manual_seed(seed)
    s = SurfelSet.empty(ns, sh_degree=sh_degree, sb_lobes=lobes)
    s.means = torch.randn(ns, 3, generator=g)
    s.quats = torch.randn(ns, 4, generator=g)
    s.log_scales = torch.randn(ns, 2, generator=g) * 0.5 - 3
    s.sh = torch.randn(*s.sh.shape, generator=g)
    if lobes:
        s.sb = torch.randn(ns, lobes, 6, generator=g)
    s.eps = torch.rand(ns, generator=g) * 0.05
    G = GaussianSet.empty(ng, sh_degree=sh_degree, sb_lobes=lobes, opacity_activation="linear")
    G.means = torch.randn(ng, 3, generator=g)
    G.quats = torch.randn(ng, 4, generator=g)
    G.log_scales = torch.randn(ng, 3, generator=g) * 0.5 - 4
    G.opacity_raw = torch.rand(ng, generator=g)
    G.sh = torch.randn(*G.sh.shape, generator=g)
    if lobes:
        G.sb = torch.randn(ng, lobes, 6, generator=g)
    return pack_surfels(s), pack_gaussians(G)


@pytest.mark.parametrize("ns,ng,chunk", [(1, 130, 7), (0, 5, 2), (7, 0, 3), (33, 1000, 64), (200, 3, 1000)]
                         + [(n, m, c) for n, m, c in np.random.default_rng(0).integers(1, 400, (12, 3))])
def test_layout_round_trip(tmp_path, ns, ng, chunk):
    ps, pg = _packed(int(ns), int(ng), seed=int(ns) * 7 + int(ng))
    path = write_dpweb(tmp_path / "m.dpweb", ps, pg, RenderSettings(background=(1.0, 1.0, 1.0)),
                       bounds=(np.zeros(3), 2.0), chunk=int(chunk))
    raw = path.read_bytes()
    assert raw[:8] == MAGIC
    n = int.from_bytes(raw[8:12], "little")
    assert (12 + n) % 16 == 0
    header, s2, g2 = read_dpweb(path)
    assert header["gaussians"]["count"] == ng and len(header["gaussians"]["blocks"]) == math.ceil(ng / chunk)
    offsets = [b["offset"] + 12 + n for b in header["surfels"]["blocks"] + header["gaussians"]["blocks"]]
    assert all(o % 16 == 0 for o in offsets) and offsets == sorted(offsets)
    for a, b in ((ps, s2), (pg, g2)):
        assert np.array_equal(quantise(a).data, b.data)
        assert np.array_equal(a.data[:, :4], b.data[:, :4])  # positions, eps, opacity: exact
        assert (b.sh_degree, b.sb_lobes) == (a.sh_degree, a.sb_lobes)


def test_quantisation_error_is_that_of_half_floats():
    ps, pg = _packed(50, 500, sh_degree=3, lobes=0)
    for p in (ps, pg):
        q = quantise(p).data[:, 4:]
        d = p.data[:, 4:]
        big = np.abs(d) >= 6.2e-5
        assert np.all(np.abs(q - d)[big] <= np.abs(d)[big] * 2.0 ** -11)
        assert np.all(np.abs(q - d)[~big] <= 3e-8)


def test_out_of_range_values_are_refused(tmp_path):
    ps, pg = _packed(3, 3)
    pg.data[1, 20] = 1e6
    with pytest.raises(SceneError, match="half-float"):
        write_dpweb(tmp_path / "m.dpweb", ps, pg, RenderSettings(), bounds=(np.zeros(3), 1.0))
    assert not (tmp_path / "m.dpweb").exists()


def test_truncated_file_is_named(tmp_path):
    ps, pg = _packed(5, 50)
    path = write_dpweb(tmp_path / "m.dpweb", ps, pg, RenderSettings(), bounds=(np.zeros(3), 1.0), chunk=8)
    raw = path.read_bytes()
    (tmp_path / "cut.dpweb").write_bytes(raw[: len(raw) - 100])
    with pytest.raises(SceneError, match="truncated"):
        read_dpweb(tmp_path / "cut.dpweb")
    (tmp_path / "x.dpweb").write_bytes(b"hello world, not a model")
    with pytest.raises(SceneError, match="magic"):
        read_dpweb(tmp_path / "x.dpweb")


def test_quantised_render_matches_full_precision(tiny_full_run):
    """export-web's own check: the GL render of the stored rows against the full-precision rows."""
    from dpges.web.export import ExportWebConfig, export_web

    out = tiny_full_run.parent / "site_q"
    r = export_web(ExportWebConfig(model=tiny_full_run, out_dir=out, verify=True))
    assert r["psnr"] >= 40.0, r
    assert r["dpweb_bytes"] * 2.5 < r["ply_bytes"]
    header, s, g = read_dpweb(out / "model.dpweb")
    assert (s.count, g.count) == (r["n_surfels"], r["n_gaussians"])


def test_serve_converts_a_ply_once_and_redoes_a_changed_one(tiny_full_run, tmp_path, monkeypatch):
    import shutil

    from dpges.web.serve import web_copy

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    ply = tmp_path / "m" / "model.ply"
    ply.parent.mkdir()
    shutil.copy(tiny_full_run / "model.ply", ply)
    first = web_copy(ply)
    assert first.exists() and first.parent == tmp_path / "cache" / "dpges" / "web"
    stamp = first.stat().st_mtime_ns
    assert web_copy(ply) == first and first.stat().st_mtime_ns == stamp  # reused, not rewritten
    header, s, g = read_dpweb(first)
    assert s.count > 0 and g.count > 0
    data = ply.read_bytes()
    ply.write_bytes(data)  # same bytes, new modification time: converted again
    import os

    os.utime(ply, ns=(stamp + 10**9, stamp + 10**9))
    assert web_copy(ply) != first


def test_dpges_serve_serves_the_web_format(tiny_full_run, tmp_path):
    """`dpges serve RUN`: the page is pointed at the converted model.dpweb (surfels first)."""
    import os
    import re
    import signal
    import subprocess
    import sys
    import urllib.request

    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    proc = subprocess.Popen([sys.executable, "-m", "dpges", "serve", str(tiny_full_run), "--port", "0", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        m = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        cfg = json.loads(urllib.request.urlopen(m.group(1) + "viewer-config.json", timeout=10).read())
        assert cfg == {"url": "model.dpweb"}
        head = urllib.request.urlopen(m.group(1) + "model.dpweb", timeout=10).read(8)
        assert head == MAGIC
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    assert proc.returncode == 0
