"""Training benchmark: DP-GES (full) vs the GES-mode baseline on NeRF-Synthetic lego.

    .venv/bin/python benchmarks/train_lego.py [--data ../shared/data/nerf_synthetic_200/lego]
        [--preset cpu] [--modes full ges] [--out benchmarks/results/train_lego]

Each mode trains with the same preset (same iteration counts and primitive budget), then is
evaluated on the test views (PSNR, SSIM, LPIPS-VGG/Alex when the weights are cached).  Prints a
table and writes ``<out>/results.json``.  Runs already finished in ``<out>`` are reused, and an
interrupted run resumes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    from dpges.eval.evaluate import EvalConfig, evaluate
    from dpges.atomic import atomic_write_json
    from dpges.train.config import TrainConfig
    from dpges.train.pipeline import train

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared/data/nerf_synthetic_200/lego")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--modes", nargs="+", default=["full", "ges"])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/train_lego")
    ap.add_argument("--max-test-views", type=int, default=0, help="evaluate on the first N test views (0: all)")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if not args.data.exists():
        print(f"no dataset at {args.data}; pass --data", file=sys.stderr)
        return 2
    results = {}
    for mode in args.modes:
        run = args.out / mode
        t0 = time.perf_counter()
        resume = (run / "config.json").exists()
        summary = train(TrainConfig(data=args.data, out=run, preset=args.preset, mode=mode, resume=resume,
                                    threads=args.threads))
        if not summary["finished"]:
            print(f"{mode}: training interrupted; run again to resume", file=sys.stderr)
            return 130
        r = evaluate(EvalConfig(run_dir=run, max_views=args.max_test_views))
        r.pop("per_view")
        r["wall_seconds"] = time.perf_counter() - t0
        results[mode] = r
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "results.json", {"data": str(args.data), "preset": args.preset, "results": results})

    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    print(f"\n{'mode':<6} {'PSNR':>7} {'SSIM':>7} {'LPIPS-V':>8} {'LPIPS-A':>8} {'surfels':>8} {'gauss':>8} "
          f"{'MB':>6} {'train s':>8}")
    for mode, r in results.items():
        t = sum(v for v in r["train_seconds"].values() if v)
        print(f"{mode:<6} {f(r['psnr'], '7.2f')} {f(r['ssim'], '7.4f')} {f(r['lpips_vgg'], '8.4f')} "
              f"{f(r['lpips_alex'], '8.4f')} {r['n_surfels']:>8} {r['n_gaussians']:>8} {r['storage_mb']:>6.1f} "
              f"{t:>8.0f}")
    print(f"\nwrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
