"""``dpges export-web MODEL_OR_RUN OUT_DIR``: a self-contained viewer site any static host can serve.

OUT_DIR receives the viewer (index.html, the ES modules), the shader files, programs.json,
viewer-config.json and the model in the web format (``model.dpweb``, :mod:`dpges.web.format`).
With ``--verify`` (default) a few views are rendered by the OpenGL renderer from the full-
precision rows and from the quantised ones, and their PSNR is printed.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dpges.atomic import atomic_write_bytes

__all__ = ["ExportWebConfig", "run_export_web", "export_web", "start_cameras"]


@dataclass
class ExportWebConfig:
    """Write a static browser-viewer site for a model (a run folder or a model.ply): the viewer,
    its shaders and the model in the compact web format, streamed surfels first.  Serve the
    folder with any static web server (e.g. `python -m http.server -d OUT_DIR`)."""

    model: Path = field(metadata={"exists": True})
    """model.ply or a training run folder."""
    out_dir: Path
    """Folder to write the site to (created; files of an earlier export are replaced)."""
    chunk: int = 32768
    """Gaussians per streamed block (the unit of progressive loading)."""
    verify: bool = True
    """Render 4 views from the full-precision and the quantised model with the OpenGL renderer
    and print their PSNR (needs OpenGL; a few seconds)."""

    def validate(self) -> None:
        if self.chunk < 1:
            raise ValueError(f"--chunk must be >= 1, got {self.chunk}")
        out = Path(self.out_dir)
        if out.exists() and not out.is_dir():
            raise ValueError(f"{out} is a file; OUT_DIR must be a folder (it will be created)")


def start_cameras(opened) -> tuple[list, object]:
    """Up to 8 of the run's training cameras (when its dataset is there) and the mean up vector."""
    data_path = opened.run_config.get("data")
    if not data_path or not Path(data_path).exists():
        return [], None
    try:
        data = opened.dataset()
    except Exception as exc:  # the site works without them: an orbit around the model
        print(f"dpges export-web: no start cameras ({exc})", file=sys.stderr)
        return [], None
    from dpges.render.model import mean_up

    cams = [v.camera for v in data.train]
    return cams[:8], mean_up(cams)


def export_web(cfg: ExportWebConfig) -> dict:
    from dpges.render.model import open_model
    from dpges.scene.pack import pack_gaussians, pack_surfels

    from .format import write_dpweb
    from .site import site_files

    cfg.validate()
    opened = open_model(cfg.model)
    opened.require_dpges("the browser viewer (export-web)")
    ps, pg = pack_surfels(opened.model.surfels), pack_gaussians(opened.model.gaussians)
    from dpges.render.gl import bounding_sphere

    bounds = bounding_sphere(ps, pg)
    cams, up = start_cameras(opened)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model_path = write_dpweb(out / "model.dpweb", ps, pg, opened.settings, bounds=bounds, cameras=cams, up=up,
                             chunk=cfg.chunk)
    for name, f in site_files(model_path).items():
        if name == "model.dpweb":
            continue
        data = f.data if f.data is not None else f.path.read_bytes()
        atomic_write_bytes(out / name, data)
    result = {"out": str(out), "dpweb_bytes": model_path.stat().st_size, "ply_bytes": opened.path.stat().st_size,
              "n_surfels": ps.count, "n_gaussians": pg.count}
    if cfg.verify:
        result["psnr"] = verify_quantisation(opened, ps, pg, model_path, bounds, cams)
    return result


def verify_quantisation(opened, ps, pg, written: Path, bounds, cams, size: int = 256) -> float:
    """Min PSNR over 4 views between the GL renders of the full-precision rows and of the rows
    read back from the written file (so a layout error shows up as well as the rounding)."""
    from dpges.render.gl import GLRenderer, create_context
    from dpges.render.offline import model_orbit

    from .format import read_dpweb

    _, s2, g2 = read_dpweb(written)
    views = [c.resized(size, size * c.height // max(c.width, 1) or size) for c in cams[:4]] or model_orbit(
        bounds[0], bounds[1], 4, size, size)
    ctx = create_context()
    full = GLRenderer(None, opened.settings, ctx=ctx, packed=(ps, pg))
    web = GLRenderer(None, opened.settings, ctx=ctx, packed=(s2, g2))
    worst = math.inf
    try:
        for cam in views:
            a = np.clip(full.render(cam), 0, 1)
            b = np.clip(web.render(cam), 0, 1)
            mse = float(((a - b) ** 2).mean())
            worst = min(worst, 100.0 if mse == 0 else -10 * math.log10(mse))
    finally:
        full.release()
        web.release()
        ctx.release()
    return worst


def run_export_web(cfg: ExportWebConfig) -> int:
    r = export_web(cfg)
    mb = 1e6
    line = (f"wrote {r['out']}: model.dpweb {r['dpweb_bytes'] / mb:.2f} MB ({r['n_surfels']} surfels, "
            f"{r['n_gaussians']} Gaussians) vs model.ply {r['ply_bytes'] / mb:.2f} MB "
            f"({r['ply_bytes'] / max(r['dpweb_bytes'], 1):.1f}x smaller)")
    if "psnr" in r:
        line += f"; quantised vs full-precision render: {r['psnr']:.1f} dB PSNR (min of 4 views)"
    print(line)
    print(f"serve it with: python -m http.server -d {r['out']}  (then open http://127.0.0.1:8000/)")
    return 0
