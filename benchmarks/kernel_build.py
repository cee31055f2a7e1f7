"""First-use compile time of the C++ kernels: one after another (as each op first needs its
kernel, the behaviour before ``prebuild``) against :func:`dpges.kernels._build.prebuild`
(side by side, one thread per core), each in a fresh process with an empty build folder.

    .venv/bin/python benchmarks/kernel_build.py [--rounds 1] [--note TEXT] [--out benchmarks/results/kernel_build.json]

Prints a table (wall seconds, compiler CPU seconds) and writes JSON.  Compiles only: nothing
is trained.  The wall-time ratio is only meaningful on an otherwise quiet machine; the CPU
seconds are what the compiles cost whatever else runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
from dpges.kernels import _build
t0 = time.perf_counter()
if sys.argv[1] == "prebuild":
    _build.prebuild(wait=True)
else:
    for name, sources in _build.EXTENSIONS.items():
        _build.load_extension(name, sources)
wall = time.perf_counter() - t0
ch = resource.getrusage(resource.RUSAGE_CHILDREN)
missing = [n for n in _build.EXTENSIONS if n not in _build._loaded]
print(json.dumps({"wall_s": wall, "compiler_cpu_s": ch.ru_utime + ch.ru_stime, "not_built": missing}))
"""


def run(mode: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="dpges-build-bench-") as d:
        env = {**os.environ, "DPGES_BUILD_DIR": d, "PYTHONPATH": str(ROOT)}
        env.pop("DPGES_BACKEND", None)
        p = subprocess.run([sys.executable, "-c", CHILD, mode], env=env, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"{mode} build failed:\n{p.stderr[-2000:]}")
        return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=1, help="repetitions, alternating which mode goes first")
    ap.add_argument("--out", type=Path, default=Path("dpges-bench/kernel_build.json"))
    ap.add_argument("--note", default="", help="how the machine was loaded etc., stored in the JSON")
    args = ap.parse_args()
    rows = {"sequential": [], "prebuild": []}
    for r in range(args.rounds):
        order = ("sequential", "prebuild") if r % 2 == 0 else ("prebuild", "sequential")
        for mode in order:
            res = run(mode)
            rows[mode].append(res)
            print(f"round {r}: {mode:10s} wall {res['wall_s']:6.1f} s, compiler CPU {res['compiler_cpu_s']:6.1f} s",
                  flush=True)

    def med(xs):
        xs = sorted(xs)
        return xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2])

    summary = {m: {k: med([x[k] for x in v]) for k in ("wall_s", "compiler_cpu_s")} for m, v in rows.items()}
    ratio = summary["sequential"]["wall_s"] / summary["prebuild"]["wall_s"]
    print("\n| build | wall s (median) | compiler CPU s |\n|---|---|---|")
    for m, s in summary.items():
        print(f"| {m} | {s['wall_s']:.1f} | {s['compiler_cpu_s']:.1f} |")
    print(f"\nsequential / prebuild wall time: {ratio:.2f}x on {os.cpu_count()} cores")
    sys.path.insert(0, str(ROOT))
    from dpges.bench.machine import machine_info

    doc = {"benchmark": "kernel_build", "note": args.note, "rounds": rows, "median": summary, "wall_ratio": ratio,
           "machine": machine_info()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
