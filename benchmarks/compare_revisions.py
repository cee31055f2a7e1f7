"""Training speed and quality of two revisions, measured side by side on this machine (issue 14's
before/after evidence: on a noisy 2-core machine only a ratio measured in the same session is
honest).

    .venv/bin/python benchmarks/compare_revisions.py OLD_REV DATA [--new REV] [--seeds 3] [--threads 2]
        [--preset cpu] [--demo] [--work DIR] [--out benchmarks/results/speed_compare.json]

``OLD_REV`` (and ``--new REV``; default: this checkout as it is, uncommitted changes included) is
checked out with ``git worktree add --detach`` into ``WORK/old`` (``WORK/new``) and run with this
checkout's virtual environment, its own code first on ``PYTHONPATH`` and its own kernel build
folder (``DPGES_BUILD_DIR=WORK/<side>/build``), so the two sides never share compiled kernels.
Each side first compiles its kernels with a short warm-up run on DATA (not timed), then, for every
seed, the two sides train one after the other, alternating which goes first so that a slow
stretch of the machine does not favour one side:

    python -m dpges train DATA WORK/<side>/seed<k> --preset P --seed k --threads T
    python -m dpges eval WORK/<side>/seed<k>          (with the new side's code: --eval-code)

It records the wall time of the training command, the seconds of every stage (``stages.json``),
test PSNR / SSIM / LPIPS-VGG, and prints a table of per-seed values, means, spreads and the
old/new ratio of the means.  ``--demo`` also times ``python -m dpges demo`` on each side with
fresh kernels (an empty build folder: the demo's promise includes the first compilation).

Runs are reused when WORK already holds their result (``metrics.json``), so an interrupted
comparison continues; delete WORK to start over.  The machine (CPU model, flags, cores) and both
commits are in the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def checkout(rev: str, where: Path) -> str:
    """A detached worktree of ``rev`` at ``where`` (reused when it is already that commit)."""
    commit = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    if (where / ".git").exists():
        if git("rev-parse", "HEAD", cwd=where) == commit:
            return commit
        git("worktree", "remove", "--force", str(where))
    where.parent.mkdir(parents=True, exist_ok=True)
    git("worktree", "add", "--detach", str(where), commit)
    return commit


def run_side(code: Path, build: Path, args: list[str], log: Path) -> float:
    """Run ``python -m dpges ARGS`` with ``code`` first on the path; returns the wall seconds."""
    env = {**os.environ, "PYTHONPATH": str(code), "DPGES_BUILD_DIR": str(build)}
    t0 = time.perf_counter()
    with open(log, "a") as fh:
        rc = subprocess.run([sys.executable, "-m", "dpges", *args], cwd=code, env=env, stdout=fh,
                            stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise RuntimeError(f"python -m dpges {' '.join(args)} (code {code}) failed with {rc}; see {log}")
    return time.perf_counter() - t0


def train_and_eval(side: dict, data: Path, seed: int, a: argparse.Namespace, evaluator: dict) -> dict:
    """Train ``side`` for ``seed`` and evaluate the run with ``evaluator``'s code (a side)."""
    run = side["work"] / f"seed{seed}"
    result = side["work"] / f"seed{seed}.json"
    if result.exists():
        return json.loads(result.read_text())
    if run.exists():  # an interrupted training: its wall time would be partial, so start it again
        shutil.rmtree(run)
    log = side["work"] / f"seed{seed}.log"
    wall = run_side(side["code"], side["build"], ["train", str(data), str(run), "--preset", a.preset, "--seed",
                                                  str(seed), "--threads", str(a.threads), "--log-every", "100"], log)
    run_side(evaluator["code"], evaluator["build"], ["eval", str(run)], log)
    stages = json.loads((run / "stages.json").read_text())
    m = json.loads((run / "eval" / "metrics.json").read_text())
    row = {"seed": seed, "wall_s": wall, "stage_s": {k: v.get("seconds") for k, v in stages.items()},
           **{k: m.get(k) for k in ("psnr", "ssim", "lpips_vgg", "n_surfels", "n_gaussians", "num_views")}}
    result.write_text(json.dumps(row, indent=1))
    return row


def demo(side: dict, a: argparse.Namespace) -> dict:
    result = side["work"] / "demo.json"
    if result.exists():
        return json.loads(result.read_text())
    out, build = side["work"] / "demo", side["work"] / "demo_build"
    for p in (out, build):
        shutil.rmtree(p, ignore_errors=True)
    wall = run_side(side["code"], build, ["demo", "--out-dir", str(out), "--threads", str(a.threads)],
                    side["work"] / "demo.log")
    m = json.loads((out / "run" / "eval" / "metrics.json").read_text())
    row = {"wall_s": wall, **{k: m.get(k) for k in ("psnr", "ssim", "lpips_vgg")}}
    result.write_text(json.dumps(row, indent=1))
    return row


def summary(values: list[float]) -> dict:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"mean": None, "spread": None, "n": 0}
    return {"mean": statistics.fmean(vals), "spread": max(vals) - min(vals), "n": len(vals)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("old", help="the revision measured against (a commit, tag or branch)")
    p.add_argument("data", type=Path, help="dataset folder, e.g. ../shared/data/nerf_synthetic_200/lego")
    p.add_argument("--new", default=None, help="the new revision (default: this checkout as it is)")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--preset", default="cpu", choices=("cpu", "paper", "tiny"))
    p.add_argument("--demo", action="store_true", help="also time `dpges demo` with fresh kernels on each side")
    p.add_argument("--no-train", action="store_true", help="skip the trainings (with --demo: the demo only)")
    p.add_argument("--eval-code", choices=("new", "own"), default="new",
                   help="evaluate both sides' runs with the new side's code (default: one metric implementation; "
                        "old revisions may not evaluate on today's torch) or each with its own")
    p.add_argument("--work", type=Path, default=Path("dpges-bench/compare_revisions"))
    p.add_argument("--out", type=Path, default=Path("dpges-bench/compare_revisions.json"))
    a = p.parse_args(argv)
    if not a.data.exists():
        p.error(f"DATA {a.data} does not exist")
    if a.seeds < 1 or a.threads < 0:
        p.error("--seeds must be >= 1 and --threads >= 0")
    from dpges.bench.machine import machine_info

    work = a.work.resolve()
    sides = {"old": {"work": work / "old", "code": work / "old" / "code", "rev": a.old}}
    sides["old"]["commit"] = checkout(a.old, sides["old"]["code"])
    if a.new is None:
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
        sides["new"] = {"work": work / "new", "code": ROOT, "rev": "working tree",
                        "commit": git("rev-parse", "HEAD") + (" + uncommitted changes" if dirty else "")}
    else:
        sides["new"] = {"work": work / "new", "code": work / "new" / "code", "rev": a.new}
        sides["new"]["commit"] = checkout(a.new, sides["new"]["code"])
    for name, side in sides.items():
        side["build"] = side["work"] / "build"
        side["work"].mkdir(parents=True, exist_ok=True)
    data = a.data.resolve()
    rows: dict[str, list[dict]] = {"old": [], "new": []}
    if not a.no_train:
        for name, side in sides.items():  # compile each side's kernels outside the timed runs
            warm = side["work"] / "warmup"
            if not (warm / "model.ply").exists():
                print(f"[{name}] compiling kernels (warm-up run) ...", flush=True)
                shutil.rmtree(warm, ignore_errors=True)
                try:
                    run_side(side["code"], side["build"], ["train", str(data), str(warm), "--preset", "tiny",
                                                           "--iters-a", "300", "--iters-b", "20", "--iters-c", "20",
                                                           "--threads", str(a.threads)], side["work"] / "warmup.log")
                except RuntimeError as exc:  # the kernels compiled before whatever stopped it
                    print(f"  (warm-up did not finish: {exc})", flush=True)
        for seed in range(a.seeds):
            order = ("old", "new") if seed % 2 == 0 else ("new", "old")
            for name in order:
                print(f"[{name}] seed {seed}: training ...", flush=True)
                evaluator = sides["new"] if a.eval_code == "new" else sides[name]
                rows[name].append(train_and_eval(sides[name], data, seed, a, evaluator))
    demos = {name: demo(side, a) for name, side in sides.items()} if a.demo else {}

    def agg(name: str) -> dict:
        r = rows[name]
        stages = sorted({k for x in r for k in x["stage_s"]})
        return {"wall_s": summary([x["wall_s"] for x in r]),
                "stage_s": {k: summary([x["stage_s"].get(k) for x in r]) for k in stages},
                **{k: summary([x[k] for x in r]) for k in ("psnr", "ssim", "lpips_vgg")}}

    doc = {"note": "benchmarks/compare_revisions.py: both sides trained in this session on this machine, "
                   "alternating order per seed; ratio = old mean / new mean (> 1: new is faster)",
           "machine": machine_info(a.threads or None), "data": str(data), "preset": a.preset, "threads": a.threads,
           "eval_code": a.eval_code,
           "sides": {n: {"rev": s["rev"], "commit": s["commit"]} for n, s in sides.items()},
           "runs": rows, "demo": demos}
    if not a.no_train:
        doc["aggregate"] = {n: agg(n) for n in rows}
    lines = [f"old {sides['old']['commit'][:10]} ({a.old}) vs new {sides['new']['commit'][:10]}; {data.name}, "
             f"preset {a.preset}, {a.threads} thread(s), {a.seeds} seed(s)", "",
             "| what | old | new | old/new |", "|---|---|---|---|"]

    def line(label: str, o, n, fmt: str, ratio: bool) -> None:
        def f(x):
            return "n/a" if x is None else format(x, fmt)
        r = f"{o / n:.2f}x" if ratio and o and n else ""
        lines.append(f"| {label} | {f(o)} | {f(n)} | {r} |")

    if not a.no_train:
        ag = doc["aggregate"]
        line("training wall s (mean)", ag["old"]["wall_s"]["mean"], ag["new"]["wall_s"]["mean"], ".0f", True)
        for k in ag["old"]["stage_s"]:
            line(f"stage {k} s (mean)", ag["old"]["stage_s"][k]["mean"], ag["new"]["stage_s"].get(k, {}).get("mean"),
                 ".0f", True)
        for k, fmt in (("psnr", ".2f"), ("ssim", ".4f"), ("lpips_vgg", ".4f")):
            line(f"{k} mean", ag["old"][k]["mean"], ag["new"][k]["mean"], fmt, False)
            line(f"{k} spread", ag["old"][k]["spread"], ag["new"][k]["spread"], fmt, False)
    if demos:
        line("demo wall s (fresh kernels)", demos["old"]["wall_s"], demos["new"]["wall_s"], ".0f", True)
        line("demo psnr", demos["old"]["psnr"], demos["new"]["psnr"], ".2f", False)
    print("\n".join(lines))
    doc["table_md"] = "\n".join(lines)
    from dpges.atomic import atomic_write_json

    a.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(a.out, doc)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
