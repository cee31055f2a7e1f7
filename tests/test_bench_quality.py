"""``dpges bench quality``: table contents, spreads and verdicts, reuse of finished runs, failed rows."""

from __future__ import annotations

import json

import pytest

from dpges.bench.quality import aggregate, compare
from dpges.cli import main

ARGS = ["--variants", "full", "ges", "--seeds", "2", "--preset", "tiny", "--iters-a", "250", "--iters-b", "20",
        "--iters-c", "20", "--budget", "800", "--no-lpips", "--no-fps", "--threads", "2", "--no-progress"]


def test_verdicts_need_a_difference_beyond_both_spreads():
    a = aggregate([{"seed": 0, "psnr": 30.0}, {"seed": 1, "psnr": 30.4}])["psnr"]
    b = aggregate([{"seed": 0, "psnr": 29.0}, {"seed": 1, "psnr": 29.2}])["psnr"]
    assert a["mean"] == pytest.approx(30.2) and a["spread"] == pytest.approx(0.4) and a["n"] == 2
    assert compare(a, b, True) == "better" and compare(b, a, True) == "worse"
    c = aggregate([{"seed": 0, "psnr": 29.5}, {"seed": 1, "psnr": 30.5}])["psnr"]  # spread 1.0 > |diff|
    assert compare(a, c, True) == "within spread"
    one = aggregate([{"seed": 0, "psnr": 40.0}])["psnr"]
    assert compare(one, b, True) == "one seed: no claim"
    assert compare(a, b, False) == "worse"  # lower is better (LPIPS)
    failed = aggregate([{"seed": 0, "psnr": 30.0}, {"seed": 1, "error": "boom"}])
    assert failed["seeds"] == 1 and failed["failed"] == ["seed 1: boom"]


def test_quality_bench_writes_tables_and_reuses_runs(tiny_scene, tmp_path, capsys):
    out = tmp_path / "q"
    # seed 1 of ges holds a run with other options: that row fails, the others go on
    bad = out / tiny_scene.name / "ges" / "seed1"
    bad.mkdir(parents=True)
    assert main(["train", str(tiny_scene), str(bad), "--mode", "ges", "--print-config"]) == 0
    (bad / "config.json").write_text(capsys.readouterr().out)  # the cpu preset: not what the bench asks for
    assert main(["bench", "quality", str(tiny_scene), "--out", str(out), *ARGS]) == 1  # 1: a row failed
    folder = out / tiny_scene.name
    table = json.loads((folder / "table.json").read_text())
    full, ges = table["variants"]["full"], table["variants"]["ges"]
    assert full["seeds"] == 2 and full["psnr"]["n"] == 2 and len(full["psnr"]["values"]) == 2
    assert full["psnr"]["spread"] == pytest.approx(max(full["psnr"]["values"]) - min(full["psnr"]["values"]))
    assert ges["seeds"] == 1 and "other options" in ges["failed"][0]
    row = table["runs"]["ges"][0]
    assert row["reused_stages"] == ["A"] and row["config"]["mode"] == "ges" and row["config"]["seed"] == 0
    assert table["runs"]["full"][1]["config"]["seed"] == 1
    assert table["machine"]["cores"] >= 1 and "cpu" in table["machine"] and "git" in table["revision"]
    md = (folder / "table.md").read_text()
    assert "| full | 2 |" in md and "| ges (failed: seed 1:" in md and "one seed: no claim" in md
    csv_text = (folder / "table.csv").read_text().splitlines()
    assert csv_text[0].startswith("variant,seeds,psnr_mean,psnr_spread") and len(csv_text) == 3
    # the second invocation trains nothing: every finished run is reused
    stamps = {p: p.stat().st_mtime_ns for p in folder.glob("*/seed*/model.ply")}
    capsys.readouterr()
    assert main(["bench", "quality", str(tiny_scene), "--out", str(out), *ARGS]) == 1
    assert "training" not in capsys.readouterr().err
    assert stamps == {p: p.stat().st_mtime_ns for p in folder.glob("*/seed*/model.ply")}
    assert json.loads((folder / "table.json").read_text())["variants"]["full"]["psnr"] == full["psnr"]


def test_unknown_variant_is_an_option_error(tiny_scene, tmp_path, capsys):
    assert main(["bench", "quality", str(tiny_scene), "--variants", "full", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown nope" in capsys.readouterr().err


def test_reader_options_reach_every_run(tmp_path, capsys):
    """--resolution / --images / --test-every go into each run's TrainConfig (the real-capture tables
    train at --resolution 4), and a resolution no reader takes is refused before anything trains."""
    from dpges.bench.quality import QualityConfig, train_config

    cfg = QualityConfig(datasets=(tmp_path,), resolution=4, images="images_2", test_every=5,
                        undistort_dir=tmp_path / "und")
    for variant in ("full", "ges", "3dgs"):
        t = train_config(cfg, tmp_path, variant, 1, tmp_path / "run", None)
        assert (t.resolution, t.images, t.test_every, t.seed) == (4, "images_2", 5, 1)
        assert t.undistort_dir == tmp_path / "und" / tmp_path.name  # one copy per dataset
    default = train_config(QualityConfig(datasets=(tmp_path,)), tmp_path, "full", 0, tmp_path / "run", None)
    assert (default.resolution, default.images, default.test_every, default.undistort_dir) == (-1, None, 8, None)
    assert main(["bench", "quality", str(tmp_path), "--resolution", "3", "--out", str(tmp_path / "q")]) == 2
    assert "--resolution 3" in capsys.readouterr().err
    assert not (tmp_path / "q").exists()
