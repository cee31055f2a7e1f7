"""``dpges bench report``: the HTML page from fabricated quality / popping results (no training):
self-contained, every piece present, missing pieces as notes, option errors, the CLI."""

from __future__ import annotations

import base64
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dpges.atomic import atomic_write_json, json_safe
from dpges.bench.quality import aggregate
from dpges.bench.report import ReportConfig, crop_centre, read_log, run_report
from dpges.configs import OptionError

W = H = 24
VIEWS = ("r_0", "r_1")
#: variant -> per-seed (psnr, lpips_vgg); None: the seed failed
RESULTS = {
    "full": [(20.0, 0.30), (20.2, 0.31)],
    "ges": [(18.0, 0.20), (18.1, 0.21)],  # PSNR worse, LPIPS better than full
    "layers2": [(19.9, 0.30), (20.3, 0.31)],  # within spread
    "no-ls": [None, None],  # failed on every seed
}
POP_MEANS = {"full": (0.1234, 0.2345), "ges": (0.3456, None)}  # None: every pair skipped


def _png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr.astype(np.uint8)).save(path)


def _log(path: Path, variant: str, seed: int) -> None:
    recs = []
    if variant == "ges":
        recs.append({"stage": "A", "event": "reused", "source": f"/gone/scn/full/seed{seed}", "time": 0.0})
    stages = ("C",) if variant == "ges" else ("A", "B", "C")
    for s in stages:
        for it in range(0, 50, 10):  # iterations restart at 0 per stage
            recs.append({"stage": s, "iter": it, "loss": 0.2 / (it + 1), "psnr": 15 + it / 10 + seed,
                         "n_surfels": 0 if s == "B" else 40 + it, "n_gaussians": 500 + it})
        recs.append({"stage": s, "event": "stage_done", "iterations": 50, "seconds": 1.0})
    torn = "\n{\"stage\": \"C\", \"iter\"" if (variant, seed) == ("full", 1) else ""  # a killed run's last line
    path.write_text("\n".join(json.dumps(r) for r in recs) + torn)


def _run(root: Path, variant: str, seed: int, psnr: float) -> None:
    run = root / variant / f"seed{seed}"
    run.mkdir(parents=True)
    _log(run / "log.jsonl", variant, seed)
    rng = np.random.default_rng(seed + 7 * len(variant))
    per_view = []
    for k, v in enumerate(VIEWS):
        gt = rng.integers(0, 255, (H, W, 3))
        err = np.zeros((H, W, 3))
        err[5 + k, 17, :] = 200  # the largest error of this view
        _png(run / "eval" / "gt" / f"{v}.png", gt)
        _png(run / "eval" / "renders" / f"{v}.png", np.clip(gt + 10, 0, 255))
        _png(run / "eval" / "error" / f"{v}.png", err)
        per_view.append({"view": f"test/{v}", "psnr": psnr + k})
    (run / "eval" / "metrics.json").write_text(json.dumps({"per_view": per_view, "psnr": psnr}))


def build_inputs(tmp: Path) -> tuple[Path, Path]:
    """A quality folder with one dataset (table.json recording absolute run paths that are gone,
    the runs beside it) and a popping JSON."""
    quality = tmp / "quality"
    root = quality / "scn"
    runs: dict[str, list[dict]] = {}
    for variant, seeds in RESULTS.items():
        runs[variant] = []
        for seed, res in enumerate(seeds):
            row = {"variant": variant, "seed": seed, "run": f"/gone/scn/{variant}/seed{seed}"}
            if res is None:
                row.update(error="RuntimeError: out of memory", traceback="Traceback ...\nRuntimeError")
            else:
                psnr, lp = res
                _run(root, variant, seed, psnr)
                row.update(psnr=psnr, ssim=0.9, lpips_vgg=lp, lpips_alex=lp / 2, n_surfels=40, n_gaussians=500,
                           storage_mb=0.5 + len(variant) / 10, num_views=2,
                           train_minutes={"A": 0.5, "B": 0.2, "C": 0.1} if variant != "ges" else
                           {"A": 0.5, "C": 0.1},
                           reused_stages=["A"] if variant == "ges" else [],
                           fps_1080p={"fps": None, "note": "not measured: no GL here"} if variant == "layers2"
                           else {"fps": 30.0 + seed})
            runs[variant].append(row)
    table = {"dataset": "scn", "data": "/gone/scn-data", "preset": "tiny", "seeds": 2, "reference": "full",
             "test_views": "2", "variants": {v: aggregate(rs) for v, rs in runs.items()}, "runs": runs,
             "descriptions": {v: f"the {v} variant" for v in RESULTS},
             "machine": {"cpu": "Test CPU", "isa": ["avx2"], "cores": 2, "threads": 1, "gpu": None, "os": "Linux",
                         "python": "3.11", "torch": "2.x"},
             "revision": {"dpges": "0.1.0", "git": "0123456789abcdef", "dirty": False},
             "date": "2026-01-02T03:04:05+0000"}
    atomic_write_json(root / "table.json", json_safe(table))  # sorted keys, as quality.py writes it

    models = []
    for name, means in POP_MEANS.items():
        offsets = {}
        for k, mean in zip((1, 3), means):
            curve = [0.1, None, 0.15, 0.12] if mean is not None else [None, None]
            offsets[str(k)] = {"curve": curve, "mean": mean, "pairs": sum(c is not None for c in curve),
                               "skipped": sum(c is None for c in curve)}
        models.append({"model": f"/gone/scn/{name}/seed0", "ply": "x", "surfels": 40, "gaussians": 500,
                       "offsets": offsets})
    popping = tmp / "popping.json"
    atomic_write_json(popping, {"benchmark": "popping", "offsets": [1, 3], "models": models,
                                "path": {"data": "/gone/scn-data", "poses": ["test/r_0", "test/r_1"], "between": 3,
                                         "frames": 5, "width": W, "height": H},
                                "protocol": {"description": "exact-flow warp, FLIP",
                                             "departure": "comparable only within dpges bench popping"}})
    return quality, popping


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return build_inputs(tmp_path_factory.mktemp("report"))


@pytest.fixture(scope="module")
def page(inputs, tmp_path_factory):
    quality, popping = inputs
    out = tmp_path_factory.mktemp("page") / "report.html"
    assert run_report(ReportConfig(out=out, quality=quality, popping=popping, views=2, crop=8)) == 0
    return out.read_text(encoding="utf-8")


def _imgs(text: str) -> list[str]:
    return re.findall(r"<img\b[^>]*>", text)


def test_page_is_self_contained(page):
    assert page.startswith("<!DOCTYPE html>")
    assert 'src="http' not in page and "<link" not in page and "<script" not in page and "url(" not in page
    imgs = _imgs(page)
    # curves + bars + 2 views x (gt + 3 variants with images x 2) x (full + crop) + popping
    assert len(imgs) == 2 + 2 * 7 * 2 + 1
    for tag in imgs:
        src = re.search(r'src="([^"]*)"', tag).group(1)
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"


def test_page_holds_table_verdicts_and_popping(page):
    for v in RESULTS:
        assert f">{v}<" in page
    assert '<span class="verdict v-worse">worse</span> / <span class="verdict v-better">better</span>' in page
    assert '<span class="verdict v-within-spread">within spread</span>' in page
    assert 'class="verdict v-reference">reference</span>' in page
    assert "20.10 ± 0.10" in page  # full's PSNR, formatted as table.md formats it
    assert page.index(">full<") < page.index(">ges<") < page.index(">layers2<")  # reference first
    for label in ("preset", "tiny", "Test CPU", "git 0123456789", "2026-01-02T03:04:05+0000"):
        assert label in page
    assert "0.1234" in page and "0.2345" in page and "0.3456" in page
    assert "n/a (all pairs skipped)" in page
    assert "comparable only within dpges bench popping" in page


def test_page_notes_failed_variant_fps_and_reuse(page):
    assert "no-ls failed on every seed: seed 0: RuntimeError: out of memory" in page
    assert "no-ls: failed, no images" in page  # one placeholder column in the image grid
    assert "layers2: no FPS bar (not measured: no GL here)" in page
    assert "ges: stage A reused from full/seed0" in page
    assert page.count("unreadable line(s)") == 1  # the torn last line of full / seed 1
    assert "not found" not in page  # runs found beside table.json although the recorded paths are gone
    assert "could not be built" not in page


def test_crop_is_centred_on_the_largest_error():
    err = np.zeros((40, 50, 3), np.uint8)
    err[30, 12] = 90
    assert crop_centre(err, 8) == (30, 12)
    err[:] = 255  # saturated everywhere but a dark band: the maximum with the most error around it
    err[:, :20] = 0
    r, c = crop_centre(err, 8)
    assert c >= 22


def test_read_log_splits_stages_and_keeps_the_last_record(tmp_path):
    p = tmp_path / "log.jsonl"
    lines = [{"stage": "A", "iter": 0, "loss": 1.0}, {"stage": "A", "iter": 10, "loss": 0.5},
             {"stage": "B", "iter": 0, "loss": 0.9}, {"stage": "A", "iter": 10, "loss": 0.4},  # resumed
             {"stage": "C", "event": "reused", "source": "/x/full/seed0"}]
    p.write_text("\n".join(json.dumps(r) for r in lines) + "\nnot json\n")
    per, reused, bad = read_log(p)
    assert [r["loss"] for r in per["A"]] == [1.0, 0.4] and [r["iter"] for r in per["B"]] == [0]
    assert reused == {"C": "/x/full/seed0"} and bad == 1


def test_missing_popping_log_and_images_are_notes(inputs, tmp_path, monkeypatch):
    import shutil

    quality, _ = inputs
    q = tmp_path / "q"
    shutil.copytree(quality, q)
    (q / "scn" / "ges" / "seed0" / "log.jsonl").unlink()
    shutil.rmtree(q / "scn" / "layers2" / "seed0" / "eval")
    monkeypatch.chdir(tmp_path)  # no dpges-bench/popping.json here
    out = tmp_path / "r.html"
    assert run_report(ReportConfig(out=out, quality=q / "scn" / "table.json", views=1)) == 0
    text = out.read_text()
    assert "no popping results: dpges-bench/popping.json not found" in text
    assert "ges seed 0: no training log" in text
    assert "no layers2 render" in text and "layers2: no evaluation images" in text
    assert len(_imgs(text)) == 2 + 1 * 5 * 2  # no popping plot; layers2's two cells are placeholders
    if "matplotlib.pyplot" in sys.modules:  # the report never draws through pyplot: nothing left open
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []


def test_bad_options_are_option_errors(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(OptionError, match=rf"--quality {re.escape(str(missing))}: no such file or folder"):
        run_report(ReportConfig(out=tmp_path / "r.html", quality=missing))
    (tmp_path / "empty").mkdir()
    with pytest.raises(OptionError, match=r"--quality .*empty: no table.json there"):
        run_report(ReportConfig(out=tmp_path / "r.html", quality=tmp_path / "empty"))
    with pytest.raises(OptionError, match=r"ending in \.html"):
        run_report(ReportConfig(out=tmp_path / "r.pdf", quality=tmp_path / "empty"))
    with pytest.raises(OptionError, match=r"--popping .*: no such file or folder"):
        run_report(ReportConfig(out=tmp_path / "r.html", quality=tmp_path / "empty", popping=missing))
    assert not (tmp_path / "r.html").exists()


def test_cli_end_to_end(inputs, tmp_path, capsys):
    from dpges.cli import main

    quality, popping = inputs
    out = tmp_path / "page.html"
    assert main(["bench", "report", str(out), "--quality", str(quality), "--popping", str(popping),
                 "--views", "1", "--crop", "6"]) == 0
    assert out.is_file() and "dpges bench report" in out.read_text()
    assert f"wrote {out}" in capsys.readouterr().out
    assert main(["bench", "report", str(tmp_path / "x.html"), "--quality", str(tmp_path / "nope")]) == 2
    assert "--quality" in capsys.readouterr().err


def test_camera_elevations_recover_known_rings():
    from dpges.data.camera import Camera
    from dpges.render.offline import camera_elevations

    target = np.array([0.3, -0.2, 0.5])
    cams, want = [], []
    for elev in (5.0, 30.0, 60.0):  # full rings, so the cameras' mean up is the world's z
        for k in range(12):
            a, e = 2 * np.pi * k / 12, np.radians(elev)
            eye = target + 4.0 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            cams.append(Camera.look_at(eye, target, [0, 0, 1], 50.0, 50.0, 16.0, 16.0, 32, 32))
            want.append(elev)
    np.testing.assert_allclose(camera_elevations(cams), want, atol=1e-6)


def test_elevation_gaps_bin_by_elevation():
    from dpges.bench.report import elevation_gaps

    elev = {f"v{k}": float(k) for k in range(6)}
    ref = {f"v{k}": 20.0 for k in range(6)}
    other = {f"v{k}": 20.0 + (3.0 if k < 2 else 0.0) + (k == 5) for k in range(6)}
    assert elevation_gaps(ref, other, elev) == [(0.0, 1.0, 2, 3.0), (2.0, 3.0, 2, 0.0), (4.0, 5.0, 2, 0.5)]
    assert elevation_gaps(ref, {"v0": 21.0}, elev) == [(0.0, 0.0, 1, 1.0)]  # one common view: one bin


def test_page_has_the_per_view_elevation_section(inputs, tmp_path, monkeypatch):
    import dpges.bench.report as report

    quality, popping = inputs
    out = tmp_path / "r.html"
    # the fixture's dataset is gone: without cameras the section is a note
    assert run_report(ReportConfig(out=out, quality=quality, popping=popping, views=0)) == 0
    assert "no camera elevations (no run folder with a config.json)" in out.read_text(encoding="utf-8")
    monkeypatch.setattr(report, "_test_elevations", lambda table, table_dir: ({"r_0": 10.0, "r_1": 40.0}, None))
    assert run_report(ReportConfig(out=out, quality=quality, popping=popping, views=0)) == 0
    page = out.read_text(encoding="utf-8")
    sec = page[page.index("Per-view differences by camera elevation"):page.index("Test views")]
    assert "10..10 deg (1 views)" in sec and "40..40 deg (1 views)" in sec
    # seed means per view: full 20.1 / 21.1, ges 18.05 / 19.05, layers2 20.1 / 21.1
    assert '<td class="name">ges</td><td>-2.05</td><td>-2.05</td>' in sec
    assert '<td class="name">layers2</td><td>+0.00</td><td>+0.00</td>' in sec
    assert "no-ls" not in sec  # failed everywhere: no points
    assert len(_imgs(sec)) == 1
