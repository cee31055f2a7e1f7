"""Where a trained model's composite spends its pixels: fit vs generalisation, peel truncation,
background weight (the diagnosis of docs/METHOD.md §17.2).

For each run (a folder with model.ply and config.json; its dataset must be where config.json says):

* train / test PSNR on every ``--every``-th view (any model: DP-GES or a sorted baseline), so a
  gap between two models can be split into fitting the training images and generalising;
* for DP-GES models, on the object pixels of every ``--every``-th test view (ground-truth alpha >
  0.99) and for K = the model's layers and K + 1 (at most 4):
  - ``k_frags``: share with at least K surfel fragments (the peel is full),
  - ``cut``: share with K fragments and T_K > 0.05 (truncated: the rest of the rim stack is
    dropped and the Gaussians behind D~_K are culled, METHOD.md §4.3),
  - ``uncovered``: share with T_K > 0.5,
  - ``bg_weight``: mean weight of the background in C = (C_s + C_G) / (1 + W_G), i.e. T_K / (1 + W_G).

    python benchmarks/composite_stats.py RUN [RUN ...] [--every 10] [--out stats.json]

Prints a table and writes JSON.  Rendering only (a few seconds per view on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from dpges.atomic import atomic_write_json
from dpges.render.model import open_model
from dpges.render.offline import frame_renderer, model_params, options_from_settings, render_view
from dpges.train.common import psnr_of

CUT_T = 0.05
UNCOVERED_T = 0.5


def split_psnr(opened, data, every: int) -> dict[str, float]:
    render = frame_renderer(opened, "dpges")
    bg = tuple(float(c) for c in data.background)
    out = {}
    for split in ("train", "test"):
        views = getattr(data, split)[::every]
        vals = [psnr_of(render(v.camera, bg).clamp(0, 1), data.image(v)) for v in views]
        out[split] = float(np.mean(vals)) if vals else float("nan")
    return out


@torch.no_grad()
def peel_stats(opened, data, every: int, num_layers: int) -> dict[str, float]:
    opts = options_from_settings(opened.settings)
    opts.num_layers = num_layers
    params = model_params(opened.model, "cpu")
    acc = []
    for view in data.test[::every]:
        alpha = data.alpha(view)
        if alpha is None:
            continue
        obj = (alpha.squeeze(-1) > 0.99).numpy()
        if not obj.any():
            continue
        out = render_view(params, view.camera, opts, background=data.background)
        n = out.peel.n_layers.numpy()
        t_k = out.peel.trans[..., -1].numpy()
        bgw = t_k / (1.0 + out.splat.weight.numpy())
        full = n == num_layers
        acc.append([full[obj].mean(), (full & (t_k > CUT_T))[obj].mean(), (t_k > UNCOVERED_T)[obj].mean(),
                    bgw[obj].mean()])
    if not acc:
        return {}
    a = np.mean(acc, 0)
    return {"k_frags": float(a[0]), "cut": float(a[1]), "uncovered": float(a[2]), "bg_weight": float(a[3])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--every", type=int, default=10, help="every N-th view of each split (default 10)")
    ap.add_argument("--out", type=Path, default=None, help="JSON output (default: none)")
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error("--every must be >= 1")
    torch.set_num_threads(1)
    results = {}
    for run in args.runs:
        opened = open_model(run, quiet=True)
        data = opened.dataset()
        if data is None:
            print(f"{run}: no dataset known (config.json); skipped", file=sys.stderr)
            continue
        row = {"psnr": split_psnr(opened, data, args.every)}
        if opened.settings.kind == "dpges":
            k = opened.settings.num_layers
            row["peel"] = {str(kk): peel_stats(opened, data, args.every, kk) for kk in sorted({k, min(k + 1, 4)})}
        results[str(run)] = row
        p = row["psnr"]
        line = f"{run}: train {p['train']:.2f} dB, test {p['test']:.2f} dB"
        for kk, st in row.get("peel", {}).items():
            if st:
                line += (f"; K={kk}: >=K fragments {st['k_frags']:.3f}, cut {st['cut']:.3f}, "
                         f"uncovered {st['uncovered']:.3f}, background weight {st['bg_weight']:.4f}")
        print(line)
    if args.out is not None:
        atomic_write_json(args.out, {"every": args.every, "cut_t": CUT_T, "uncovered_t": UNCOVERED_T, "runs": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
