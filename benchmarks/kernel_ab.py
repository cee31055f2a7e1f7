"""Time the compiled kernels of two source trees on the same inputs, captured from a real run.

The per-iteration profile (``dpges bench train-profile``) times whole iterations, whose other
parts and the machine's drift blur a kernel change of 10-30 %.  This script isolates the kernels:

1. ``capture``: builds stages A, B and C from a training run's checkpoints (as train-profile
   does), runs one iteration of each, and saves the arguments of every call of a compiled op
   (``torch.ops.dpges_*``): the real primitive counts, screen sizes and gradients.
2. ``time``: loads the kernels of the tree it runs from and times every captured call
   (fastest of ``--reps`` calls, one kernel thread by default: the work is deterministic, so the
   minimum is the time least disturbed by other processes).  Where the tree's backward takes a
   hand-over from its forward that the capture lacks (``pair_rows`` of the sorted rasterizers),
   the tree's own forward on the captured arguments supplies it, so that the backward is timed
   as training runs it.
3. ``compare OLD NEW``: runs ``time`` from each tree (``PYTHONPATH`` and a separate
   ``DPGES_BUILD_DIR`` per tree), alternating OLD, NEW, NEW, OLD, ... ``--rounds`` times, and
   prints per call the fastest over rounds and the ratio OLD / NEW.  Alternating keeps the ratio
   honest on a machine whose speed drifts.

    python benchmarks/kernel_ab.py capture LEGO --run RUN --out inputs.pt
    python benchmarks/kernel_ab.py compare /path/old_tree /path/new_tree inputs.pt --out ab.json

Only timing: it does not compare outputs (the tests do that against the PyTorch reference).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

#: ops that are not worth timing (thread settings, tiny helpers)
SKIP = {"set_threads", "num_threads", "exp_fast"}


class _Recorder:
    """Stands in for ``torch.ops.<ext>``: forwards every call and keeps its arguments."""

    def __init__(self, name, ns, calls):
        self._name, self._ns, self._calls = name, ns, calls

    def __getattr__(self, op):
        fn = getattr(self._ns, op)

        def call(*args):
            if op not in SKIP:  # every call of the iteration: "ext.op#k" is the k-th call of op
                k = sum(1 for key in self._calls if key.startswith(f"{self._name}.{op}#"))
                self._calls[f"{self._name}.{op}#{k}"] = [a.detach().clone() if hasattr(a, "detach") else a
                                                        for a in args]
            return fn(*args)

        return call


def capture(data: Path, run: Path, out: Path) -> None:
    import torch

    from dpges.bench.train_profile import _build
    from dpges.data.dataset import load_dataset
    from dpges.kernels import _build as kb
    from dpges.train.checkpoint import load_checkpoint
    from dpges.train.config import TrainConfig

    cfg = TrainConfig(**{**json.loads((run / "config.json").read_text()), "data": data, "out": run})
    rcfg = cfg.resolve(bounded=None)
    scene = load_dataset(data, num_random_points=rcfg.init_points, seed=rcfg.seed)
    rcfg = cfg.resolve(bounded=scene.bounded)
    results = {k: load_checkpoint(run / "checkpoints" / f"stage_{k}_result.pt")["result"] for k in "AB"}
    for ext in kb.EXTENSIONS:  # loaded once, so that every stage's calls go through the recorders
        _load(ext)
    captured = {}
    for name in "ABC":
        calls: dict = {}
        stage, start = _build(name, rcfg, scene, results, 0.5, run)
        saved = dict(kb._loaded)
        try:
            for ext, ns in saved.items():
                kb._loaded[ext] = _Recorder(ext, ns, calls)
            stage.step()
        finally:
            kb._loaded.update(saved)
        captured[name] = {"start": start, "calls": calls}
        print(f"stage {name} ({start}): {', '.join(sorted(calls))}", file=sys.stderr)
    torch.save(captured, out)
    print(f"wrote {out}")


def time_ops(inputs: Path, reps: int, threads: int) -> dict:
    import torch

    from dpges.kernels import _build as kb

    import dpges

    captured = torch.load(inputs, weights_only=False)
    res = {"_tree": str(Path(dpges.__file__).resolve().parent.parent)}
    with kb.kernel_threads(threads):
        for stage, entry in captured.items():
            for key, args in sorted(entry["calls"].items()):
                ext, op = key.split("#")[0].split(".")
                fn = getattr(_load(ext), op)
                args = _with_handover(fn, key, args, entry["calls"], _load(ext))
                fn(*args)  # warm-up
                ts = []
                for _ in range(reps):
                    t0 = time.perf_counter()
                    fn(*args)
                    ts.append(time.perf_counter() - t0)
                res[f"{stage} {key}"] = 1000.0 * min(ts)
    return res


#: backwards whose last, optional argument is their forward's last output (from 21986a2 on)
HANDOVER_OPS = {"dpges_raster2dgs.backward": "pair_rows", "dpges_raster3dgs.backward": "pair_rows"}


def _with_handover(fn, key: str, args: list, calls: dict, ns) -> list:
    """``args`` of a captured backward call, matched to this tree's backward: the hand-over of the
    tree's own forward is appended where its backward takes one the capture lacks (a capture made
    before the hand-over existed), and dropped where the capture has one this tree's backward does
    not take (an older tree), so that the backward is timed as training runs it.  Other calls
    unchanged."""
    op_key, k = key.split("#")
    if op_key not in HANDOVER_OPS:
        return args
    names = [a.name for a in fn.default._schema.arguments]
    if len(args) == len(names) + 1:
        return list(args[:-1])
    fwd_key = op_key.replace("backward", "forward") + "#" + k
    if names[len(args):] != [HANDOVER_OPS[op_key]] or fwd_key not in calls:
        return args
    outs = ns.forward(*calls[fwd_key])
    return [*args, outs[-1]]


def _load(ext: str):
    from dpges.kernels import _build as kb

    return kb.load_extension(ext, kb.EXTENSIONS[ext])


def compare(old: Path, new: Path, inputs: Path, rounds: int, reps: int, threads: int, out: Path | None) -> None:
    sides = {"old": old, "new": new}
    per: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    for r in range(rounds):
        order = ["old", "new"] if r % 2 == 0 else ["new", "old"]  # drift favours neither side
        for side in order:
            tree = sides[side]
            env = {**os.environ, "PYTHONPATH": str(tree), "DPGES_BUILD_DIR": str(Path(tree) / ".kbuild")}
            proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "time", str(inputs), "--reps",
                                   str(reps), "--threads", str(threads)], env=env, cwd="/", capture_output=True,
                                  text=True)
            if proc.returncode != 0:
                sys.exit(f"{side} ({tree}) failed:\n{proc.stderr[-3000:]}")
            got = json.loads(proc.stdout.strip().splitlines()[-1])
            imported = Path(got.pop("_tree"))
            if imported != Path(tree).resolve():
                sys.exit(f"{side}: the timing run imported dpges from {imported}, not {tree}")
            for k, v in got.items():
                per[side].setdefault(k, []).append(v)
            print(f"round {r + 1}/{rounds}: {side} done", file=sys.stderr)
    rows = []
    for k in sorted(set(per["old"]) | set(per["new"])):  # an op only one side has: nan on the other
        o, n = min(per["old"].get(k, [float("nan")])), min(per["new"].get(k, [float("nan")]))
        rows.append({"op": k, "old_ms": o, "new_ms": n, "ratio": o / n if n else float("nan")})
    print("stage op | old ms | new ms | old / new")
    print("--- | --- | --- | ---")
    for r in rows:
        print(f"{r['op']} | {r['old_ms']:.2f} | {r['new_ms']:.2f} | {r['ratio']:.2f}")
    if out is not None:
        doc = {"benchmark": "kernel_ab", "old": str(old), "new": str(new), "inputs": str(inputs), "rounds": rounds,
               "reps": reps, "threads": threads, "rows": rows, "raw": per}
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(out)
        print(f"wrote {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("capture")
    c.add_argument("data", type=Path)
    c.add_argument("--run", type=Path, required=True)
    c.add_argument("--out", type=Path, required=True)
    t = sub.add_parser("time")
    t.add_argument("inputs", type=Path)
    t.add_argument("--reps", type=int, default=15)
    t.add_argument("--threads", type=int, default=1)
    m = sub.add_parser("compare")
    m.add_argument("old", type=Path)
    m.add_argument("new", type=Path)
    m.add_argument("inputs", type=Path)
    m.add_argument("--rounds", type=int, default=4)
    m.add_argument("--reps", type=int, default=15)
    m.add_argument("--threads", type=int, default=1)
    m.add_argument("--out", type=Path)
    a = ap.parse_args()
    if a.cmd == "capture":
        capture(a.data, a.run, a.out)
    elif a.cmd == "time":
        print(json.dumps(time_ops(a.inputs, a.reps, a.threads)))
    else:
        compare(a.old, a.new, a.inputs, a.rounds, a.reps, a.threads, a.out)


if __name__ == "__main__":
    main()
