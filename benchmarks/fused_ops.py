"""The per-iteration torch compositions that compiled ops replaced, timed against those ops.

Each row times one training step's worth of work, forward + backward, at the shapes of a trained
lego-200 run (random data of those shapes: the cost does not depend on the values):

* ``colour_A``: stage A's splat colours, 24 000 splats, SH degree 3: ``torch.cat([sh_dc, sh_rest])``
  + ``view_dirs`` + the compiled ``sh_colour``, against ``colour_at`` (directions and the two
  coefficient leaves inside the kernel);
* ``colour_C``: stage C's Gaussian colours, 40 000 Gaussians, spherical beta with 2 lobes on a DC-only
  leaf: ``view_dirs`` + the compiled ``sb_colour``, against ``colour_at`` (which also hands the
  lobe terms from the forward to the backward);
* ``normal_A``: stage A's normal consistency at 200x200: ``depth_to_normal`` and the weighted mean
  in torch (the reference), against ``normal_consistency_from_depth``'s kernel.

Both sides run in this process, alternating, at 1 and 2 kernel threads with torch's own ops on one
thread (as ``dpges train`` runs them); the table gives the faster of two medians per side.

    .venv/bin/python benchmarks/fused_ops.py [--reps 40] [--out dpges-bench/fused_ops.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _median_ms(fn, reps: int) -> float:
    for _ in range(5):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def _cases():
    from dpges.kernels.colour import colour_at, sb_colour, sh_colour, view_dirs
    from dpges.kernels.geometry import normal_consistency_from_depth

    g = torch.Generator().manual_seed(0)

    def leaf(*shape):
        return torch.randn(*shape, generator=g).requires_grad_(True)

    campos = torch.tensor([3.0, 1.0, 2.0])
    n = 24_000
    m, dc, rest = leaf(n, 3), leaf(n, 1, 3), leaf(n, 15, 3)
    m2, dc2, sb = leaf(40_000, 3), leaf(40_000, 1, 3), leaf(40_000, 2, 6)
    depth = (torch.rand(200, 200, generator=g) + 2.0).requires_grad_(True)
    normal, alpha = leaf(200, 200, 3), torch.rand(200, 200, generator=g)
    V, K = torch.eye(4), torch.tensor([[200.0, 0.0, 100.0], [0.0, 200.0, 100.0], [0.0, 0.0, 1.0]])
    return {
        "colour_A": (lambda: sh_colour(torch.cat([dc, rest], 1), view_dirs(m, campos), 3).sum().backward(),
                     lambda: colour_at(m, campos, dc, rest, 3).sum().backward()),
        "colour_C": (lambda: sb_colour(dc2, sb, view_dirs(m2, campos), 0).sum().backward(),
                     lambda: colour_at(m2, campos, dc2, None, 0, sb=sb).sum().backward()),
        "normal_A": (lambda: normal_consistency_from_depth(normal, depth, alpha, V, K, backend="torch").backward(),
                     lambda: normal_consistency_from_depth(normal, depth, alpha, V, K, backend="cpp").backward()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=40, help="timed calls per median")
    ap.add_argument("--out", type=Path, default=Path("dpges-bench/fused_ops.json"))
    args = ap.parse_args(argv)
    from dpges.bench.machine import machine_info
    from dpges.kernels._build import kernel_threads

    rows = []
    cases = _cases()
    for threads in (1, 2):
        with kernel_threads(threads):
            for name, (old, new) in cases.items():
                o = min(_median_ms(old, args.reps), _median_ms(old, args.reps))
                w = min(_median_ms(new, args.reps), _median_ms(new, args.reps))
                rows.append({"op": name, "threads": threads, "torch_ms": o, "compiled_ms": w, "ratio": o / w})
    print("op | threads | torch composition ms | compiled op ms | ratio")
    print("--- | --- | --- | --- | ---")
    for r in rows:
        print(f"{r['op']} | {r['threads']} | {r['torch_ms']:.2f} | {r['compiled_ms']:.2f} | {r['ratio']:.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from dpges.atomic import atomic_write_json

    atomic_write_json(args.out, {"benchmark": "fused_ops", "machine": machine_info(), "reps": args.reps,
                                 "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
