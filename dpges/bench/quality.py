"""``dpges bench quality``: the paper's quality tables, reproduced with seeds (docs/METHOD.md §8.4, §10, §11).

For every dataset, variant and seed it trains a run (or reuses a finished one) under
``OUT/<dataset>/<variant>/seed<k>``, evaluates it on the test views and aggregates per variant:
mean and spread (max − min) over the seeds of PSNR, SSIM, LPIPS-VGG (3DGS/GES convention: inputs
in [0, 1]) and LPIPS-Alex (lpips package convention: inputs in [−1, 1]); training minutes per
stage; primitive counts; storage; FPS at 1920x1080 from the OpenGL renderer (DP-GES models; the
sorted baselines have no GL renderer).  Per dataset it writes ``table.md``, ``table.csv`` and
``table.json`` (the aggregates and every run's row: its exact config, the git revision and the
machine).

Runs are resumable (an interrupted one continues with ``--resume``), finished ones are skipped,
a failed one is a row saying why.  Variants that share stages with the full model of the same
seed take them over (``dpges train --reuse-stages``): the layer / loss / switch ablations
train only stage C; base, ges and ges-dens start after stage A; sh-colour retrains B and C
(stage B's colour model changes).

Claims: a variant is "better" or "worse" than the reference (the first variant, normally full)
only where the difference of the means exceeds both spreads; otherwise "within spread"; with one
seed the table makes no claim.
"""

from __future__ import annotations

import csv
import io
import json
import statistics
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

__all__ = ["QualityConfig", "VARIANTS", "run_quality", "aggregate", "compare"]

#: variant -> (dpges train options, what it is).  The ablation rows of the paper (METHOD.md §8.4).
VARIANTS: dict[str, tuple[dict, str]] = {
    "full": ({}, "DP-GES Full: SB colour, MCMC Gaussians, 3 layers, w = 30"),
    "base": ({"mode": "base"}, "DP-GES Base: GES's SH colour and densification"),
    "ges": ({"mode": "ges"}, "GES: 1 layer, w = 255, no transmittance gradient"),
    "3dgs": ({"mode": "3dgs"}, "sorted 3D Gaussians, MCMC densification, same budget (3DGS-MCMC / DBS style)"),
    "2dgs": ({"mode": "2dgs"}, "stage A's 2DGS alone, grown to the same budget"),
    "layers2": ({"num_layers": 2}, "Full with 2 peeled layers"),
    "layers4": ({"num_layers": 4}, "Full with 4 peeled layers"),
    "no-trans-grad": ({"trans_grad": False}, "Full without the transmittance gradient"),
    "no-ls": ({"lambda_s": 0.0}, "Full without L_s"),
    "no-lscale": ({"lambda_scale": 0.0}, "Full without L_scale"),
    "no-lt": ({"lambda_t": 0.0}, "Full without L_t"),
    "no-split": ({"split": False}, "Full without large-Gaussian splitting"),
    "raw-eps": ({"eps_smooth": False}, "Full with the raw margin 2(s_u + s_v)"),
    "sh-colour": ({"colour": "sh"}, "Full with SH instead of SB colour (= Base with MCMC densification)"),
    "ges-dens": ({"gaussian_init": "ges"}, "Full with GES densification instead of MCMC (= Base with SB colour)"),
}

#: what the paper reports for the same row (METHOD.md §11): NeRF-Synthetic averages (PSNR only)
#: for the methods, Mip-NeRF360 averages for the ablations (the paper has no ablation on
#: NeRF-Synthetic).  (PSNR, LPIPS, source)
PAPER: dict[str, tuple[Optional[float], Optional[float], str]] = {
    "full": (34.13, None, "NeRF-Syn. avg"),
    "ges": (33.37, None, "NeRF-Syn. avg"),
    "3dgs": (33.31, None, "NeRF-Syn. avg, 3DGS (DBS: 34.34)"),
    "base": (27.72, 0.197, "Mip360, Full 28.11 / 0.196"),
    "layers2": (27.02, 0.223, "Mip360, Full 28.11 / 0.196"),
    "layers4": (28.10, 0.196, "Mip360, Full 28.11 / 0.196"),
    "no-trans-grad": (27.82, 0.206, "Mip360, Full 28.11 / 0.196"),
    "no-ls": (28.05, 0.198, "Mip360, Full 28.11 / 0.196"),
    "no-lscale": (28.07, 0.203, "Mip360, Full 28.11 / 0.196"),
    "no-lt": (27.86, 0.209, "Mip360, Full 28.11 / 0.196"),
    "no-split": (28.04, 0.197, "Mip360 Table 4, Full 28.11 / 0.196"),
    "raw-eps": (28.08, 0.199, "Mip360 Table 4, Full 28.11 / 0.196"),
    "sh-colour": (27.98, 0.195, "Mip360 Table 4 (Base w/ MCMC), Full 28.11 / 0.196"),
}

#: test views of the hand-over PSNR (dpges.train.pipeline.HANDOVER_VIEWS)
HANDOVER = 20

#: the metrics aggregated over seeds: name -> higher is better
METRICS = {"psnr": True, "ssim": True, "lpips_vgg": False, "lpips_alex": False}


@dataclass
class QualityConfig:
    """Reproduce the paper's quality tables: train (or reuse) every variant on every dataset for
    several seeds, evaluate on the test views, and write per dataset a Markdown, CSV and JSON table
    of PSNR / SSIM / LPIPS (both conventions) as mean and spread over the seeds, training minutes
    per stage, primitive counts, storage and OpenGL FPS at 1080p.  Resumable: run the same command
    again to continue; finished runs are reused.  Variants: full base ges 3dgs 2dgs layers2 layers4
    no-trans-grad no-ls no-lscale no-lt no-split raw-eps sh-colour ges-dens (docs/METHOD.md §8.4)."""

    datasets: tuple[Path, ...] = field(metadata={"exists": True})
    """Dataset folders (NeRF-Synthetic, COLMAP, LLFF or Nerfstudio layout)."""
    variants: tuple[str, ...] = ("full", "ges")
    """Variants to train (the first is the reference the others are compared with)."""
    seeds: int = field(default=3, metadata={"min": 1, "max": 100})
    """Seeds per variant (0 .. N-1); the tables in the docs use 3."""
    preset: Literal["cpu", "paper", "tiny"] = "cpu"
    """Training preset of every run."""
    iters_a: Optional[int] = field(default=None, metadata={"min": 1})
    """Override stage A's iterations for every run (default: the preset's)."""
    iters_b: Optional[int] = field(default=None, metadata={"min": 0})
    """Override stage B's iterations for every run."""
    iters_c: Optional[int] = field(default=None, metadata={"min": 0})
    """Override stage C's iterations for every run."""
    budget: Optional[int] = field(default=None, metadata={"min": 1})
    """Override the primitive budget of every run."""
    images: Optional[str] = None
    """Image folder inside each scene, e.g. images_4 (as ``dpges train --images``)."""
    resolution: int = field(default=-1, metadata={"min": -1})
    """Training resolution of every run, as ``dpges train --resolution`` (3DGS's -r: 1, 2, 4, 8 or a
    target width; -1: full size, capped at 1.6k width).  The real-capture tables use 4."""
    test_every: int = field(default=8, metadata={"min": 0})
    """Every N-th image is a test view (llffhold) on COLMAP/LLFF/Nerfstudio scenes."""
    undistort_dir: Optional[Path] = None
    """Parent folder of the undistorted copies of distorted scenes: dataset D's goes to
    UNDISTORT_DIR/D (default: inside each scene, SCENE/undistorted, as dpges train; name one
    when the datasets are read-only)."""
    out: Path = Path("dpges-bench/quality")
    """Output folder: runs under OUT/<dataset>/<variant>/seed<k>, tables in OUT/<dataset>/."""
    max_views: int = field(default=0, metadata={"min": 0})
    """Evaluate on the first N test views (0: all)."""
    lpips: bool = True
    """Compute LPIPS (VGG and AlexNet)."""
    fps: bool = True
    """Time the OpenGL renderer at 1920x1080 for DP-GES models (dpges bench fps, 1 round)."""
    fps_views: int = field(default=4, metadata={"min": 1})
    """Cameras timed for the FPS column."""
    threads: int = field(default=0, metadata={"min": 0})
    """CPU threads per training run (0: all cores)."""
    progress: bool = True
    """Progress bars of the trainings."""

    def check(self) -> None:
        from dpges.configs import OptionError

        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise OptionError(f"--variants: unknown {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
        if len(set(self.variants)) != len(self.variants):
            raise OptionError("--variants: a variant is named twice")
        names = [dataset_name(d) for d in self.datasets]
        if len(set(names)) != len(names):
            raise OptionError(f"DATASETS: two datasets share the folder name ({', '.join(names)}); their tables "
                              "would collide in OUT")
        from dpges.train.config import check_resolution_option

        check_resolution_option(self.resolution)  # refused here, not as one failed row per run
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise OptionError(f"--out {self.out} is a file; choose a folder")


def dataset_name(path: Path) -> str:
    return Path(path).expanduser().resolve().name


def train_config(cfg: QualityConfig, data: Path, variant: str, seed: int, out: Path, reuse: Path | None):
    from dpges.train.config import TrainConfig

    overrides = dict(VARIANTS[variant][0])
    for k in ("iters_a", "iters_b", "iters_c", "budget"):
        if getattr(cfg, k) is not None:
            overrides[k] = getattr(cfg, k)
    return TrainConfig(data=Path(data), out=out, preset=cfg.preset, seed=seed, threads=cfg.threads,
                       reuse_stages=reuse, images=cfg.images, resolution=cfg.resolution,
                       test_every=cfg.test_every,
                       undistort_dir=None if cfg.undistort_dir is None else Path(cfg.undistort_dir) / dataset_name(data),
                       **overrides)


def _same_config(saved: dict, wanted: dict) -> list[str]:
    from dpges.train.pipeline import PLACE_FIELDS, RUNTIME_FIELDS

    skip = RUNTIME_FIELDS | PLACE_FIELDS
    return sorted(k for k in wanted if k not in skip and k in saved and saved[k] != wanted[k])


def _fps_1080p(run: Path, views: int) -> dict:
    from dpges.cli.bench import BenchConfig
    from dpges.eval.fps import FPS_SIZE, fps_benchmark
    from dpges.render.model import open_model

    cache = run / "bench" / "quality_fps.json"
    if cache.exists():
        cached = json.loads(cache.read_text())
        if cached.get("views") == views or cached.get("fps") is None and "views" not in cached:
            return cached
    opened = open_model(run, quiet=True)
    if opened.settings.kind != "dpges":
        return {"fps": None, "note": f"{opened.settings.kind}: sorted baseline, no OpenGL renderer"}
    doc = fps_benchmark(BenchConfig(which="fps", model=run, views=views, rounds=1), opened=opened, progress=False)
    res = next(r for r in doc["resolutions"] if (r["width"], r["height"]) == FPS_SIZE)
    name = f"K={opened.settings.num_layers}"
    row = next(c for c in res["configs"] if c["name"] == name)
    out = {"fps": row["fps"], "fps_source": row["fps_source"], "gl": doc["gl"].get("renderer"), "views": views,
           "config": name}
    from dpges.atomic import atomic_write_json

    atomic_write_json(cache, out)
    return out


def run_one(cfg: QualityConfig, data: Path, variant: str, seed: int, root: Path) -> dict:
    """Train (or resume, or reuse) and evaluate one run; returns its row (``error`` on failure)."""
    from dpges.configs import config_to_dict
    from dpges.data.dataset import detect_layout
    from dpges.eval.evaluate import EvalConfig, evaluate
    from dpges.train.pipeline import train

    run = root / variant / f"seed{seed}"
    ref = root / cfg.variants[0] / f"seed{seed}"
    reuse = ref if variant != cfg.variants[0] and (ref / "config.json").exists() else None
    row: dict = {"variant": variant, "seed": seed, "run": str(run)}
    t0 = time.perf_counter()
    try:
        tcfg = train_config(cfg, data, variant, seed, run, reuse)
        wanted = config_to_dict(tcfg.resolve(bounded=detect_layout(Path(data)) == "nerf_synthetic"))
        if (run / "config.json").exists():
            saved = json.loads((run / "config.json").read_text())
            diff = _same_config(saved, wanted)
            if diff:
                raise RuntimeError(f"{run} holds a run with other options ({', '.join(diff)}); delete it or choose "
                                   "another --out")
            tcfg.resume = True
        if not (run / "model.ply").exists():
            print(f"dpges bench quality: {dataset_name(data)} / {variant} / seed {seed}: training {run}",
                  file=sys.stderr)
            from dpges.atomic import atomic_write_json
            from dpges.bench.machine import code_revision, machine_info

            run.mkdir(parents=True, exist_ok=True)
            atomic_write_json(run / "machine.json", {"machine": machine_info(cfg.threads or None),
                                                      "revision": code_revision()})
            summary = train(tcfg, progress=cfg.progress)
            if not summary["finished"]:
                raise KeyboardInterrupt
        metrics_path = run / "eval" / "metrics.json"
        metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else None
        want_views = cfg.max_views
        if metrics is None or metrics.get("quality_max_views") != want_views or (
                cfg.lpips and metrics.get("lpips_vgg") is None):
            metrics = evaluate(EvalConfig(run_dir=run, max_views=want_views, lpips=cfg.lpips,
                                          undistort_dir=tcfg.undistort_dir),  # None: the run's
                               progress=cfg.progress)
            metrics["quality_max_views"] = want_views
            from dpges.atomic import atomic_write_json, json_safe

            atomic_write_json(metrics_path, json_safe({k: v for k, v in metrics.items() if k != "path"}))
        stages = json.loads((run / "stages.json").read_text())
        row.update({k: metrics.get(k) for k in ("psnr", "ssim", "lpips_vgg", "lpips_alex", "n_surfels", "n_gaussians",
                                                "storage_mb", "num_views")})
        row["train_minutes"] = {k: (v.get("seconds") or 0.0) / 60.0 for k, v in stages.items()}
        row["reused_stages"] = sorted(k for k, v in stages.items() if v.get("reused_from"))
        row["handover_psnr"] = {k: v for k, v in (("A", stages.get("A", {}).get("test_psnr")),
                                                  ("B", stages.get("B", {}).get("test_psnr")),
                                                  ("C start", stages.get("C", {}).get("test_psnr_start")),
                                                  ("C", stages.get("C", {}).get("test_psnr"))) if v is not None}
        row["config"] = json.loads((run / "config.json").read_text())
        where = json.loads((run / "machine.json").read_text()) if (run / "machine.json").exists() else {}
        row["machine"] = where.get("machine", "not recorded (trained outside dpges bench quality)")
        row["revision"] = where.get("revision", "not recorded")
        if cfg.fps:
            try:
                row["fps_1080p"] = _fps_1080p(run, cfg.fps_views)
            except Exception as exc:  # no GL here: the row keeps its quality numbers
                row["fps_1080p"] = {"fps": None, "note": f"not measured: {exc}"}
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=6)
        print(f"dpges bench quality: {variant} / seed {seed} failed: {row['error']}", file=sys.stderr)
    row["seconds"] = time.perf_counter() - t0
    return row


def aggregate(rows: list[dict]) -> dict:
    """Mean, spread (max − min) and count of each metric over the successful runs of one variant."""
    ok = [r for r in rows if "error" not in r]
    agg: dict = {"seeds": len(ok), "failed": [f"seed {r['seed']}: {r['error']}" for r in rows if "error" in r]}
    for m in METRICS:
        vals = [r[m] for r in ok if r.get(m) is not None]
        agg[m] = {"mean": statistics.fmean(vals), "spread": max(vals) - min(vals), "n": len(vals),
                  "values": vals} if vals else None
    for m in ("n_surfels", "n_gaussians", "storage_mb"):
        vals = [r[m] for r in ok if r.get(m) is not None]
        agg[m] = statistics.fmean(vals) if vals else None
    stages = sorted({k for r in ok for k in r.get("train_minutes", {})})
    agg["train_minutes"] = {k: statistics.fmean(r["train_minutes"].get(k, 0.0) for r in ok) for k in stages}
    fps = [r["fps_1080p"]["fps"] for r in ok if (r.get("fps_1080p") or {}).get("fps") is not None]
    agg["fps_1080p"] = statistics.median(fps) if fps else None
    agg["reused_stages"] = sorted({s for r in ok for s in r.get("reused_stages", [])})
    points = sorted({k for r in ok for k in r.get("handover_psnr", {})}, key=["A", "B", "C start", "C"].index)
    agg["handover_psnr"] = {k: statistics.fmean(r["handover_psnr"][k] for r in ok if k in r.get("handover_psnr", {}))
                            for k in points}
    return agg


def compare(a: dict | None, b: dict | None, higher_better: bool) -> str:
    """Verdict of variant ``a`` against reference ``b`` (aggregates of one metric)."""
    if not a or not b:
        return "n/a"
    if a["n"] < 2 or b["n"] < 2:
        return "one seed: no claim"
    diff = a["mean"] - b["mean"]
    if abs(diff) <= max(a["spread"], b["spread"]):
        return "within spread"
    return "better" if (diff > 0) == higher_better else "worse"


def _f(x, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def _m(agg: dict, key: str, fmt: str) -> str:
    v = agg.get(key)
    if not v:
        return "n/a"
    return f"{format(v['mean'], fmt)} ± {format(v['spread'] / 2, fmt)}" if v["n"] > 1 else format(v["mean"], fmt)


def table_rows(table: dict) -> list[dict]:
    """Flat rows (one per variant) for the CSV and the Markdown table."""
    ref = table["reference"]
    out = []
    for v, agg in table["variants"].items():
        paper = PAPER.get(v, (None, None, ""))
        out.append({
            "variant": v, "seeds": agg["seeds"],
            **{f"{m}_{s}": (agg[m] or {}).get(s) for m in METRICS for s in ("mean", "spread")},
            "vs_ref_psnr": "reference" if v == ref else compare(agg["psnr"], table["variants"][ref]["psnr"], True),
            "vs_ref_lpips_vgg": "reference" if v == ref else compare(agg["lpips_vgg"],
                                                                    table["variants"][ref]["lpips_vgg"], False),
            **{f"minutes_{k}": agg["train_minutes"].get(k) for k in ("A", "B", "C")},
            "surfels": agg["n_surfels"], "gaussians": agg["n_gaussians"], "storage_mb": agg["storage_mb"],
            "fps_1080p_gl": agg["fps_1080p"], "reused_stages": " ".join(agg["reused_stages"]),
            **{f"handover_{k.replace(' ', '_')}": agg.get("handover_psnr", {}).get(k) for k in ("A", "B", "C start", "C")},
            "paper_psnr": paper[0], "paper_lpips": paper[1], "paper_source": paper[2],
            "failed": "; ".join(agg["failed"]),
        })
    return out


def format_markdown(table: dict) -> str:
    ref = table["reference"]
    mach = table["machine"]
    lines = [f"# {table['dataset']} — dpges bench quality", "",
             f"Preset `{table['preset']}`, {table['test_views']} test views, seeds 0..{table['seeds'] - 1}; "
             f"{mach['cpu']} ({', '.join(mach['isa']) or 'no ISA flags'}; kernels {mach.get('kernel_build', '?')}), "
             f"{mach['cores']} cores, "
             f"{mach['threads']} threads, GPU: {mach['gpu'] or 'none'}; dpges {table['revision']['dpges']} "
             f"git {str(table['revision']['git'])[:10]}{' (dirty)' if table['revision']['dirty'] else ''}; "
             f"{table['date']}.", "",
             "Values are mean ± half the spread (max − min) over the seeds. LPIPS-VGG: 3DGS/GES convention "
             "(inputs in [0, 1]); LPIPS-Alex: lpips package convention (inputs in [−1, 1]). "
             f"'vs {ref}': better / worse only where the difference of the means exceeds both spreads. "
             "Minutes: training time per stage (a reused stage counts the run it came from). FPS: OpenGL renderer "
             "at 1920x1080 on this machine's GL. Paper: METHOD.md §11 (other data and resolution: compare "
             "orderings, not values).", "",
             f"| variant | seeds | PSNR | SSIM | LPIPS-VGG | LPIPS-Alex | vs {ref}: PSNR / LPIPS-VGG | min A/B/C | "
             "surfels | Gaussians | MB | FPS 1080p | paper PSNR / LPIPS |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lines_handover = ["", f"Hand-over PSNR (mean over seeds, first {HANDOVER} test views, each stage with its own "
                      "renderer): where runs part ways.", "", "| variant | end of A | end of B | start of C | end of C |",
                      "|---|---|---|---|---|"]
    for row, (v, agg) in zip(table_rows(table), table["variants"].items()):
        mins = "/".join(_f(row[f"minutes_{k}"], ".1f") if row[f"minutes_{k}"] else "–" for k in ("A", "B", "C"))
        if agg["reused_stages"]:
            mins += f" (reused {''.join(agg['reused_stages'])})"
        paper = "–" if row["paper_psnr"] is None else (
            f"{row['paper_psnr']:.2f} / {_f(row['paper_lpips'], '.3f')} ({row['paper_source']})")
        name = v + (f" (failed: {row['failed']})" if row["failed"] else "")
        lines.append(f"| {name} | {agg['seeds']} | {_m(agg, 'psnr', '.2f')} | {_m(agg, 'ssim', '.4f')} | "
                     f"{_m(agg, 'lpips_vgg', '.4f')} | {_m(agg, 'lpips_alex', '.4f')} | "
                     f"{row['vs_ref_psnr']} / {row['vs_ref_lpips_vgg']} | {mins} | {_f(row['surfels'], '.0f')} | "
                     f"{_f(row['gaussians'], '.0f')} | {_f(row['storage_mb'], '.1f')} | "
                     f"{_f(row['fps_1080p_gl'], '.1f')} | {paper} |")
        lines_handover.append(f"| {v} | " + " | ".join(_f(row[f'handover_{k}'], '.2f')
                                                      for k in ("A", "B", "C_start", "C")) + " |")
    return "\n".join(lines + lines_handover) + "\n"


def _write_tables(folder: Path, table: dict) -> None:
    from dpges.atomic import atomic_write_bytes, atomic_write_json, json_safe

    def atomic_write_text(path: Path, text: str) -> None:
        atomic_write_bytes(path, text.encode())

    atomic_write_json(folder / "table.json", json_safe({**table, "order": list(table["variants"])}), sort_keys=False)
    rows = table_rows(table)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(folder / "table.csv", buf.getvalue())
    atomic_write_text(folder / "table.md", format_markdown(table))


def run_quality(cfg: QualityConfig) -> int:
    from dpges.bench.machine import code_revision, machine_info

    from dpges.configs import validate_config

    validate_config(cfg)
    out = Path(cfg.out)
    failed = 0
    for data in cfg.datasets:
        root = out / dataset_name(data)
        root.mkdir(parents=True, exist_ok=True)
        runs: dict[str, list[dict]] = {v: [] for v in cfg.variants}
        try:
            for seed in range(cfg.seeds):
                for variant in cfg.variants:  # the reference first: the others reuse its stages
                    runs[variant].append(run_one(cfg, Path(data), variant, seed, root))
        except KeyboardInterrupt:
            print(f"dpges bench quality: interrupted; run the same command again to continue", file=sys.stderr)
            return 130
        views = {r.get("num_views") for rs in runs.values() for r in rs if "error" not in r}
        table = {"dataset": dataset_name(data), "data": str(Path(data).resolve()), "preset": cfg.preset,
                 "seeds": cfg.seeds, "reference": cfg.variants[0],
                 "test_views": ", ".join(str(v) for v in sorted(views)) or "n/a",
                 "variants": {v: aggregate(rs) for v, rs in runs.items()}, "runs": runs,
                 "descriptions": {v: VARIANTS[v][1] for v in cfg.variants},
                 "machine": machine_info(cfg.threads or None), "revision": code_revision(),
                 "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        _write_tables(root, table)
        failed += sum(1 for rs in runs.values() for r in rs if "error" in r)
        print(format_markdown(table))
        print(f"wrote {root / 'table.md'}, table.csv, table.json")
    return 1 if failed else 0
