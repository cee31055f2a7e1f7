"""``dpges eval RUN``: render the test views of a trained run and write ``RUN/eval/metrics.json``.

Metrics per view and averaged (the 3DGS protocol: average over test views): PSNR, SSIM (11x11
Gaussian window, σ 1.5), LPIPS-VGG with inputs in [0,1] (3DGS/GES convention) and LPIPS-Alex
(normalised inputs) when the backbone weights are in the cache (``dpges fetch-weights``;
otherwise reported as unavailable with the reason), plus primitive counts, model storage and
training time per stage.  Renders, ground truth and error images go to ``RUN/eval/``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field

from dpges.data.reader_options import ReaderOverrides
from pathlib import Path
from typing import Literal, Optional



@dataclass
class EvalConfig(ReaderOverrides):
    """Render a trained run's test views with the differentiable renderer and write
    RUN/eval/metrics.json plus renders, ground truth and error images."""

    run_dir: Path = field(metadata={"exists": True})
    """A training run folder (with model.ply and config.json), or a model.ply with --data."""
    data: Optional[Path] = field(default=None, metadata={"exists": True})
    """Dataset folder (default: the one the run was trained on)."""
    lpips: bool = True
    """Compute LPIPS (VGG and AlexNet) when the weights are cached."""
    save_images: bool = True
    """Write renders/, gt/ and error/ PNGs."""
    max_views: int = field(default=0, metadata={"min": 0})
    """Evaluate only the first N test views (0: all)."""
    renderer: Literal["dpges", "gl"] = "dpges"
    """dpges: the differentiable renderer (float images, clamped); gl: the real-time OpenGL
    renderer, scored on its 8-bit images as GES's gl_eval does."""
    backend: Literal["auto", "cpp", "torch"] = "auto"
    """Rasterizer implementation of the dpges renderer."""

    def validate(self) -> None:
        if self.max_views < 0:
            raise ValueError(f"--max-views must be >= 0 (0: all test views), got {self.max_views}")


def evaluate(cfg: EvalConfig, *, progress: bool = True) -> dict:
    from tqdm import tqdm

    import torch

    from dpges.atomic import atomic_write_json, json_safe
    from dpges.render.model import open_model
    from dpges.render.offline import frame_renderer, save_png

    from .metrics import compute_metrics

    cfg.validate()
    opened = open_model(cfg.run_dir)
    from dpges.atomic import check_writable

    check_writable(opened.path.parent / "eval")  # eval writes RUN/eval: fail before rendering
    ply, run_cfg, model = opened.path, opened.run_config, opened.model
    data_path = cfg.data or run_cfg.get("data")
    if data_path is None:
        raise FileNotFoundError(f"no dataset known for {cfg.run_dir}: pass --data DATASET_FOLDER")
    data = opened.dataset(cfg.data, overrides=cfg)
    views = data.test[: cfg.max_views] if cfg.max_views > 0 else data.test
    if not views:
        raise ValueError(f"{data_path} has no test views to evaluate")
    draw = frame_renderer(opened, cfg.renderer, cfg.backend)
    bg = data.background
    out_dir = (Path(cfg.run_dir) if Path(cfg.run_dir).is_dir() else ply.parent) / "eval"
    nets = ("vgg", "alex") if cfg.lpips else ()
    per_view = []
    t_render = 0.0
    for view in tqdm(views, desc="eval", unit="view", file=sys.stderr, disable=not progress):
        t0 = time.perf_counter()
        img = draw(view.camera, bg).clamp(0.0, 1.0)  # as the 8-bit protocol clamps
        if cfg.renderer == "gl":  # GES's gl_eval scores the 8-bit PNGs its OpenGL renderer wrote
            img = torch.floor(img * 255.0 + 0.5) / 255.0  # = the PNG (render.offline.to_uint8)
        t_render += time.perf_counter() - t0
        gt = data.image(view)
        m = compute_metrics(img, gt, lpips_nets=nets)
        m["view"] = view.name
        per_view.append(m)
        if cfg.save_images:
            stem = Path(view.name).stem
            save_png(out_dir / "renders" / f"{stem}.png", img)
            save_png(out_dir / "gt" / f"{stem}.png", gt)
            err = (img - gt).abs().mean(-1, keepdim=True).expand(-1, -1, 3) * 4.0
            save_png(out_dir / "error" / f"{stem}.png", err)

    def mean(key):
        vals = [v[key] for v in per_view if v.get(key) is not None]
        if not vals:
            return None
        vals = [min(v, 100.0) if key == "psnr" else v for v in vals]  # inf (identical) capped for averaging
        return sum(vals) / len(vals)

    stages_path = Path(ply.parent) / "stages.json"
    stages = json.loads(stages_path.read_text()) if stages_path.exists() else {}
    result = {
        "num_views": len(per_view),
        "psnr": mean("psnr"), "ssim": mean("ssim"),
        "lpips_vgg": mean("lpips_vgg"), "lpips_alex": mean("lpips_alex"),
        "lpips_vgg_note": per_view[0].get("lpips_vgg_note", "not computed (--no-lpips)"),
        "lpips_alex_note": per_view[0].get("lpips_alex_note", "not computed (--no-lpips)"),
        "n_surfels": model.num_surfels, "n_gaussians": model.num_gaussians,
        "storage_mb": ply.stat().st_size / 1e6,
        "train_seconds": {k: v.get("seconds") for k, v in stages.items()},
        "render_seconds_per_view": t_render / len(per_view),
        "image_size": [views[0].camera.width, views[0].camera.height],
        "renderer": _renderer_label(cfg, opened, draw),
        "render_settings": {"kind": opened.settings.kind, "num_layers": opened.settings.num_layers,
                            "rim_weight": opened.settings.rim_weight, "source": opened.settings_source},
        "per_view": per_view,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "metrics.json", json_safe(result))
    result["path"] = str(out_dir / "metrics.json")
    return result


def _renderer_label(cfg: EvalConfig, opened, draw) -> str:
    s = opened.settings
    if s.kind != "dpges":
        return f"dpges.kernels.sorted_render (sorted {s.kind}, backend={cfg.backend}), float images clamped to [0, 1]"
    if cfg.renderer == "gl":
        info = getattr(draw, "gl_info", None) or {}
        return (f"gl (OpenGL: {info.get('renderer', '?')}, {info.get('version', '?')}), 8-bit images, "
                f"num_layers={s.num_layers}, w={s.rim_weight:g}")
    return (f"dpges.kernels (backend={cfg.backend}), float images clamped to [0, 1], "
            f"num_layers={s.num_layers}, w={s.rim_weight:g}")


def format_summary(r: dict) -> str:
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    rows = [
        ("test views", str(r["num_views"])),
        ("PSNR (dB)", f(r["psnr"], ".2f")),
        ("SSIM", f(r["ssim"], ".4f")),
        ("LPIPS-VGG", f(r["lpips_vgg"], ".4f") + ("" if r["lpips_vgg"] is not None else f"  ({r['lpips_vgg_note']})")),
        ("LPIPS-Alex", f(r["lpips_alex"], ".4f") + ("" if r["lpips_alex"] is not None else "")),
        ("surfels / Gaussians", f"{r['n_surfels']} / {r['n_gaussians']}"),
        ("model.ply (MB)", f"{r['storage_mb']:.2f}"),
        ("train time (s)", ", ".join(f"{k} {v:.0f}" for k, v in r["train_seconds"].items() if v is not None) or "n/a"),
        ("render (ms/view)", f"{1000 * r['render_seconds_per_view']:.0f}"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


def run_eval(cfg: EvalConfig) -> int:
    r = evaluate(cfg)
    print(format_summary(r))
    print(f"\nwrote {r['path']}")
    return 0
