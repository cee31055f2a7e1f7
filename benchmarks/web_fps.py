"""Browser viewer benchmark: the benchmark model of ``benchmarks/fps.py`` (~20k surfels + 200k
Gaussians, generated) in headless Chromium, WebGL2.

    .venv/bin/python benchmarks/web_fps.py [--surfels 20000] [--gaussians 200000] [--size 1920x1080]
                                           [--frames 5] [--backends swiftshader angle-llvmpipe]
                                           [--out benchmarks/results/web_fps.json]

For each Chromium backend (``swiftshader``: ``--disable-gpu``, WebGL2 on SwiftShader, what the
tests use; ``angle-llvmpipe``: ANGLE on Mesa's llvmpipe through EGL) it measures, with the
model served by ``dpges serve``'s server from the same machine:

* the export: model.dpweb size against model.ply (and the quantised-vs-full GL PSNR);
* the time from navigation to the first surfel picture (the surfel block arrived and was
  drawn) and to the full model, for the web format and for the plain model.ply;
* frames per second at ``--size`` for K = 3 and GES mode (K = 1, w = 255): ``dpges.benchmark``
  draws each frame and forces it to complete (a 1-pixel readPixels), median over the frames;
  never requestAnimationFrame deltas.

Prints a table and writes JSON (atomically) with the browser's WebGL renderer string.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BACKENDS = {
    "swiftshader": ["--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
    "angle-llvmpipe": ["--use-gl=angle", "--use-angle=gl-egl", "--ignore-gpu-blocklist"],
}
COMMON = ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
          "--disable-component-update", "--disable-sync"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--surfels", type=int, default=20_000)
    ap.add_argument("--gaussians", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--backends", nargs="+", choices=sorted(BACKENDS), default=["swiftshader", "angle-llvmpipe"])
    ap.add_argument("--model-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/web_fps.json")
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from dpges.atomic import atomic_write_json
    from dpges.eval.fps import PROCEDURAL_MODEL_DESCRIPTION, procedural_model
    from dpges.scene.ply import save_ply
    from dpges.web.export import ExportWebConfig, export_web
    from dpges.web.serve import make_server

    chromium = shutil.which("chromium")
    if chromium is None:
        print("needs Debian's chromium (apt-get install chromium)", file=sys.stderr)
        return 2
    d = args.model_dir or Path(tempfile.gettempdir()) / "dpges_fps_model"
    ply = Path(d) / f"s{args.surfels}_g{args.gaussians}_seed{args.seed}" / "model.ply"
    if not ply.exists():
        print(f"generating {args.surfels} surfels + {args.gaussians} Gaussians -> {ply}", file=sys.stderr)
        save_ply(ply, procedural_model(args.surfels, args.gaussians, seed=args.seed))
    site = ply.parent / "site"
    t0 = time.perf_counter()
    exp = export_web(ExportWebConfig(model=ply, out_dir=site, verify=True))
    exp["export_seconds"] = time.perf_counter() - t0
    w, h = (int(v) for v in args.size.split("x"))
    doc = {"model": {"generated": PROCEDURAL_MODEL_DESCRIPTION, "n_surfels": exp["n_surfels"],
                     "n_gaussians": exp["n_gaussians"]},
           "export": {"ply_mb": exp["ply_bytes"] / 1e6, "dpweb_mb": exp["dpweb_bytes"] / 1e6,
                      "ratio": exp["ply_bytes"] / exp["dpweb_bytes"], "quantised_vs_full_psnr_db": exp.get("psnr"),
                      "seconds": exp["export_seconds"]},
           "size": [w, h], "frames": args.frames, "backends": {}}
    servers = {}
    for kind, path in (("dpweb", site / "model.dpweb"), ("ply", ply)):
        srv, url = make_server(path, "127.0.0.1", 0, quiet=True)
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        servers[kind] = (srv, url)
    try:
        with sync_playwright() as p:
            for backend in args.backends:
                b = p.chromium.launch(executable_path=chromium, args=COMMON + BACKENDS[backend])
                row: dict = {}
                for kind in ("dpweb", "ply"):
                    page = b.new_page(viewport={"width": 1280, "height": 800})
                    t_nav = time.perf_counter()
                    page.goto(f"{servers[kind][1]}?size={w}x{h}")
                    first = page.evaluate("dpges.surfelsReady")
                    done = page.evaluate("dpges.ready")
                    if "error" in done:
                        raise RuntimeError(f"{backend} {kind}: {done['error']}")
                    row[kind] = {"first_surfels_ms": first.get("ms"), "full_model_ms": done.get("ms"),
                                 "wall_to_full_s": time.perf_counter() - t_nav}
                    if kind == "dpweb":
                        row["info"] = page.evaluate("dpges.state().info")
                        for name, opts in (("K3", {"ges": False, "numLayers": 3}), ("ges", {"ges": True})):
                            page.evaluate(f"dpges.benchmark(1, {json.dumps(opts)})")  # warm-up: compile
                            r = page.evaluate(f"dpges.benchmark({args.frames}, {json.dumps(opts)})")
                            row[name] = {"median_ms": r["median"], "fps": 1000.0 / r["median"], "times_ms": r["times"]}
                        row["ratio_K3_over_ges"] = row["K3"]["fps"] / row["ges"]["fps"]
                    page.close()
                b.close()
                doc["backends"][backend] = row
                print(f"{backend}: {row['info']['renderer']}", file=sys.stderr)
    finally:
        for srv, _ in servers.values():
            srv.shutdown()
            srv.server_close()
    atomic_write_json(args.out, doc)
    print(f"model: {exp['n_surfels']} surfels + {exp['n_gaussians']} Gaussians (generated); "
          f"model.ply {doc['export']['ply_mb']:.1f} MB -> model.dpweb {doc['export']['dpweb_mb']:.1f} MB "
          f"({doc['export']['ratio']:.1f}x), quantised vs full GL render {doc['export']['quantised_vs_full_psnr_db']:.1f} dB")
    print(f"{'backend':<16}{'K=3 FPS':>9}{'GES FPS':>9}{'ratio':>7}{'1st surfels dpweb/ply (s)':>28}{'full dpweb/ply (s)':>21}")
    for name, r in doc["backends"].items():
        print(f"{name:<16}{r['K3']['fps']:>9.2f}{r['ges']['fps']:>9.2f}{r['ratio_K3_over_ges']:>7.2f}"
              f"{r['dpweb']['first_surfels_ms'] / 1e3:>14.2f} / {r['ply']['first_surfels_ms'] / 1e3:<11.2f}"
              f"{r['dpweb']['full_model_ms'] / 1e3:>9.2f} / {r['ply']['full_model_ms'] / 1e3:<9.2f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
