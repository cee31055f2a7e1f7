"""Offline rendering of a trained model with the differentiable DP-GES renderer
(``dpges.kernels``), and ``dpges render``: test/train views or an orbit to PNG / GIF / MP4.

The real-time OpenGL renderer is a separate module; this one is the reference the GL
renderer is compared against and what ``dpges eval`` measures.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

from dpges.kernels.composite import GaussianParams, RenderOptions, SurfelParams, render_dpges
from dpges.scene.params import Model


def find_model(path: Path) -> tuple[Path, dict]:
    """``path`` is a model.ply or a run folder; returns (model.ply path, run config dict or {})."""
    path = Path(path)
    if path.is_dir():
        ply = path / "model.ply"
        cfg_path = path / "config.json"
        if not ply.exists():
            raise FileNotFoundError(f"{path} has no model.ply; has the training run finished? "
                                    f"(continue it with `dpges train DATA {path} --resume`)")
    else:
        ply = path
        cfg_path = path.parent / "config.json"
        if not ply.exists():
            raise FileNotFoundError(f"{ply} does not exist")
    cfg = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
    return ply, cfg


def options_from_config(cfg: dict, backend: str = "auto") -> RenderOptions:
    """Renderer switches a run was trained with (defaults: the paper's model)."""
    return RenderOptions(num_layers=int(cfg.get("num_layers") or 3), w=float(cfg.get("rim_weight") or 30.0),
                         backend=backend)


def model_params(model: Model, device) -> tuple[SurfelParams, GaussianParams]:
    s, g = model.surfels.to(device), model.gaussians.to(device)
    return (SurfelParams(means=s.means, quats=s.quats, scales=s.scales(), sh=s.sh, eps=s.eps, sb=s.sb),
            GaussianParams(means=g.means, quats=g.quats, scales=g.scales(), opacities=g.opacities(), sh=g.sh, sb=g.sb))


@torch.no_grad()
def render_view(params: tuple[SurfelParams, GaussianParams], camera, options: RenderOptions, device="cpu",
                background=None):
    """Render one Camera; returns the RenderOutput (``.color`` (H,W,3))."""
    bg = torch.tensor(background if background is not None else camera.background, dtype=torch.float32,
                      device=device)
    return render_dpges(params[0], params[1], camera.viewmat(device), camera.K_tensor(device), camera.width,
                        camera.height, bg, options)


def orbit_cameras(cameras: list, n: int) -> list:
    """``n`` cameras on a circle around the point the reference cameras look at, at their mean
    distance and elevation, keeping their intrinsics (a smooth path for videos and popping tests)."""
    from dpges.data.camera import Camera

    centres = np.stack([c.center for c in cameras])
    fwd = np.stack([c.R[2] for c in cameras])  # camera +z in world coordinates
    # the point closest to all optical axes (least squares)
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centres, fwd):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    target = np.linalg.lstsq(A, b, rcond=None)[0]
    up = -np.mean(np.stack([c.R[1] for c in cameras]), 0)  # camera -y is "up" in OpenCV
    up /= np.linalg.norm(up)
    rel = centres - target
    radius = float(np.mean(np.linalg.norm(rel, axis=1)))
    height = float(np.mean(rel @ up))
    e1 = rel[0] - (rel[0] @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    flat = math.sqrt(max(radius**2 - height**2, 1e-12))
    ref = cameras[0]
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = target + up * height + flat * (math.cos(a) * e1 + math.sin(a) * e2)
        out.append(Camera.look_at(eye, target, up, ref.fx, ref.fy, ref.cx, ref.cy, ref.width, ref.height,
                                  background=ref.background, image_name=f"orbit_{i:04d}"))
    return out


def to_uint8(img: torch.Tensor) -> np.ndarray:
    return (img.detach().clamp(0, 1).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)


def save_png(path: Path, img: torch.Tensor | np.ndarray) -> None:
    import io

    from PIL import Image

    from dpges.atomic import atomic_write_bytes

    arr = to_uint8(img) if isinstance(img, torch.Tensor) else img
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    atomic_write_bytes(Path(path), buf.getvalue())


@dataclass
class RenderConfig:
    """Render a trained model (a run folder or a model.ply) from the dataset's test or train
    cameras, or along an orbit around them, to PNG frames, a GIF or an MP4."""

    model: Path
    """model.ply or a training run folder."""
    out: Path
    """Output: a folder for PNG frames, or a .gif / .mp4 file."""
    cameras: Literal["orbit", "test", "train"] = "orbit"
    """Which cameras: an orbit around the scene, or the dataset's test/train views."""
    data: Optional[Path] = None
    """Dataset folder for the cameras (default: the one the run was trained on)."""
    frames: int = 60
    """Number of orbit frames."""
    fps: int = 20
    """Frame rate of GIF/MP4 output."""
    backend: Literal["auto", "cpp", "torch"] = "auto"
    """Rasterizer implementation."""


def run_render(cfg: RenderConfig) -> int:
    from tqdm import tqdm

    from dpges.data.dataset import load_dataset
    from dpges.scene.ply import load_ply

    ply, run_cfg = find_model(cfg.model)
    data_path = cfg.data or run_cfg.get("data")
    if data_path is None:
        raise FileNotFoundError("no dataset known for these cameras: pass --data DATASET_FOLDER")
    data = load_dataset(data_path, downscale=int(run_cfg.get("downscale") or 1),
                        background=run_cfg.get("background"), num_random_points=0)
    views = data.test if cfg.cameras == "test" else data.train
    cams = [v.camera for v in views] if cfg.cameras != "orbit" else orbit_cameras([v.camera for v in data.train],
                                                                                    cfg.frames)
    model = load_ply(ply)
    params = model_params(model, "cpu")
    opts = options_from_config(run_cfg, cfg.backend)
    frames = []
    for cam in tqdm(cams, desc="render", unit="frame", file=sys.stderr):
        frames.append(to_uint8(render_view(params, cam, opts, background=data.background).color))
    out = Path(cfg.out)
    if out.suffix.lower() in (".gif", ".mp4"):
        import imageio.v3 as iio

        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
        if out.suffix.lower() == ".gif":
            iio.imwrite(tmp, np.stack(frames), duration=1000.0 / cfg.fps, loop=0)
        else:
            try:
                iio.imwrite(tmp, np.stack(frames), fps=cfg.fps)
            except Exception as exc:  # no ffmpeg plugin
                raise RuntimeError(f"writing {out} needs imageio-ffmpeg (pip install imageio-ffmpeg), or use .gif: {exc}")
        tmp.replace(out)
    else:
        out.mkdir(parents=True, exist_ok=True)
        for cam, f in zip(cams, frames):
            save_png(out / f"{Path(cam.image_name or 'frame').stem}.png", f)
    print(f"wrote {len(frames)} frames to {out}")
    return 0
