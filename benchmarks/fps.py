"""Real-time renderer benchmark: FPS of the OpenGL renderer at 1920x1080 for a model the size
of a trained scene (~20k surfels + 200k Gaussians), DP-GES (K = 1..4) against GES mode.

    .venv/bin/python benchmarks/fps.py [--surfels 20000] [--gaussians 200000] [--views 8] [--rounds 3]
                                       [--orbits orbit close] [--model-dir DIR] [--also MODEL_OR_RUN ...]
                                       [--out benchmarks/results/fps_llvmpipe.json]

No trained model of that size exists here, so one is generated
(:func:`dpges.eval.fps.procedural_model`, described in the JSON under ``generated``) and saved
as a model.ply under ``--model-dir`` (default: a folder in the system temp dir, reused when it
holds the same model; the file is ~60 MB and is not meant for the repository).  Then the code of
``dpges bench fps`` (:func:`dpges.eval.fps.fps_benchmark`) times it with two camera sets:

* ``orbit``: ``dpges bench fps MODEL --cameras orbit`` as is: the model has no dataset, so an
  orbit around its bounding sphere (:func:`dpges.render.offline.model_orbit`: the sphere fills
  the vertical field of view; ~11% of the pixels are covered);
* ``close``: ``dpges bench fps MODEL --matrices close_orbit.txt``: the same orbit at 2.6 units
  from the scene centre (~33% of the pixels covered), written in GES's matrices
  format (:func:`dpges.eval.fps.write_matrices`; the file is kept beside the model so GES's
  own eval can time the same cameras).

Per camera set the JSON also records the covered pixel fraction and the mean number of
peeled layers per covered pixel (K = 3).  ``--also`` times further models (e.g. a trained run)
with ``--cameras test`` (an orbit when their dataset is not there).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def close_orbit(n: int, distance: float = 2.6, elevation_deg: float = 30.0, size=(1920, 1080)):
    """``n`` cameras on a circle at ``distance`` from the scene centre, 50 degree vertical fov."""
    import numpy as np

    from dpges.data.camera import Camera

    W, H = size
    f = 0.5 * H / math.tan(math.radians(25.0))
    target = np.array([0.0, 0.0, 0.25])
    e = math.radians(elevation_deg)
    cams = []
    for i in range(n):
        a = 2 * math.pi * i / n + 0.7
        eye = target + distance * np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)])
        cams.append(Camera.look_at(eye, target, [0.0, 0.0, 1.0], f, f, W / 2, H / 2, W, H,
                                   image_name=f"close_{i:04d}"))
    return cams


def coverage(opened, cameras) -> dict:
    """Covered pixel fraction and mean peeled layers per covered pixel (K = 3), over ``cameras``."""
    import numpy as np

    from dpges.render.gl import GLRenderer

    r = GLRenderer(opened.model, opened.settings)
    cov, layers = [], []
    try:
        for cam in cameras:
            n = r.render(cam, num_layers=3, mode="layers")[..., 0] * 3.0
            hit = n > 0.5
            cov.append(float(hit.mean()))
            layers.append(float(n[hit].mean()) if hit.any() else 0.0)
    finally:
        r.release()
        r.ctx.release()
    return {"covered_fraction": float(np.mean(cov)), "layers_per_covered_pixel_K3": float(np.mean(layers))}


def generated_model(args) -> Path:
    """The procedural model's model.ply (made once per parameter set)."""
    from dpges.eval.fps import procedural_model
    from dpges.scene.ply import save_ply

    d = args.model_dir or Path(tempfile.gettempdir()) / "dpges_fps_model"
    ply = Path(d) / f"s{args.surfels}_g{args.gaussians}_seed{args.seed}" / "model.ply"
    if not ply.exists():
        print(f"generating {args.surfels} surfels + {args.gaussians} Gaussians -> {ply}", file=sys.stderr)
        save_ply(ply, procedural_model(args.surfels, args.gaussians, seed=args.seed))
    return ply


def main() -> int:
    from dpges.atomic import atomic_write_json, json_safe
    from dpges.cli.bench import BenchConfig
    from dpges.eval.fps import PROCEDURAL_MODEL_DESCRIPTION, format_table, fps_benchmark, write_matrices
    from dpges.render.model import open_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--surfels", type=int, default=20_000)
    ap.add_argument("--gaussians", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--orbits", nargs="+", choices=["orbit", "close"], default=["orbit", "close"])
    ap.add_argument("--model-dir", type=Path, default=None)
    ap.add_argument("--also", nargs="*", type=Path, default=[], help="further models or runs to time")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/fps_llvmpipe.json")
    args = ap.parse_args()
    for name in ("surfels", "gaussians", "views", "rounds"):
        if getattr(args, name) < (0 if name in ("surfels", "gaussians") else 1):
            ap.error(f"--{name} must be >= {0 if name in ('surfels', 'gaussians') else 1}")

    ply = generated_model(args)
    opened = open_model(ply)
    gen = {"generated": True, "generator": PROCEDURAL_MODEL_DESCRIPTION, "seed": args.seed,
           "ply_bytes": ply.stat().st_size}
    runs = {}
    for orbit in args.orbits:
        if orbit == "orbit":
            cfg = BenchConfig(which="fps", model=ply, cameras="orbit", views=args.views, rounds=args.rounds)
            how = f"dpges bench fps {ply.name} --cameras orbit --views {args.views} --rounds {args.rounds}"
            from dpges.render.offline import model_bounds, model_orbit

            centre, radius = model_bounds(opened.model)
            cams = model_orbit(centre, radius, args.views, 1920, 1080)
        else:
            cams = close_orbit(args.views)
            mats = write_matrices(cams, ply.parent / "close_orbit.txt")
            cfg = BenchConfig(which="fps", model=ply, matrices=mats, views=args.views, rounds=args.rounds)
            how = f"dpges bench fps {ply.name} --matrices {mats.name} --rounds {args.rounds}"
        cov = coverage(opened, cams)
        doc = fps_benchmark(cfg, opened=opened, extra={"model": gen, "command": how, "scene_coverage": cov})
        print(f"\n== {orbit}: {how}\n   covered pixels {100 * cov['covered_fraction']:.0f}%, "
              f"{cov['layers_per_covered_pixel_K3']:.2f} layers per covered pixel (K = 3)")
        print(format_table(doc))
        runs[orbit] = doc
    for other in args.also:
        o = open_model(other)
        cfg = BenchConfig(which="fps", model=other, cameras="test", views=args.views, rounds=args.rounds)
        doc = fps_benchmark(cfg, opened=o, extra={"command": f"dpges bench fps {other} --views {args.views} "
                                                             f"--rounds {args.rounds}"})
        print(f"\n== {other}")
        print(format_table(doc))
        runs[str(other)] = doc
    summary = {}
    for k, doc in runs.items():
        res = doc["resolutions"][0]
        rows = {r["name"]: r for r in res["configs"]}
        summary[k] = {"fps": {n: r["fps"] for n, r in rows.items()},
                      "ratio_k3_over_ges": res["analysis"].get("ratio_k3_over_ges", {}).get("fps"),
                      "fps_source": rows["K=3"]["fps_source"]}
    out = {"benchmark": "benchmarks/fps.py", "note": (
        "FPS of the OpenGL renderer at 1920x1080 on this machine's GL (see each run's gl); a generated model "
        "(runs.*.model.generated) stands in for a trained one. FPS = 1000 / median frame ms; GPU time = sum of "
        "the passes' GL_TIME_ELAPSED when every frame had valid timer results, else wall time. Ratios within one "
        "run are what matter: on a 2-core CPU rasteriser the absolute numbers say little about a GPU."),
        "summary": summary, "runs": runs}
    atomic_write_json(args.out, json_safe(out))
    print(f"\nsummary: {json.dumps(summary, indent=1)}\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
