"""Offline rendering of a trained model with the differentiable DP-GES renderer
(``dpges.kernels``), and ``dpges render``: test/train views or an orbit to PNG / GIF / MP4.

The real-time OpenGL renderer is a separate module; this one is the reference the GL
renderer is compared against and what ``dpges eval`` measures.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field

from dpges.data.reader_options import ReaderOverrides
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

from dpges.kernels.composite import GaussianParams, RenderOptions, SurfelParams, render_dpges
from dpges.scene.params import Model
from dpges.scene.settings import RenderSettings


def options_from_settings(settings: RenderSettings, backend: str = "auto") -> RenderOptions:
    """The differentiable renderer's switches for a model's render settings."""
    return RenderOptions(num_layers=settings.num_layers, w=settings.rim_weight, near=settings.near,
                         surfel_cutoff=settings.cutoff, gaussian_cutoff=settings.cutoff, mip=settings.mip,
                         clamp=settings.clamp, backend=backend)


def model_params(model: Model, device) -> tuple[SurfelParams, GaussianParams]:
    return model.surfels.to(device).activated(), model.gaussians.to(device).activated()


@torch.no_grad()
def render_view(params: tuple[SurfelParams, GaussianParams], camera, options: RenderOptions, device="cpu",
                background=None):
    """Render one Camera; returns the RenderOutput (``.color`` (H,W,3))."""
    bg = torch.tensor(background if background is not None else camera.background, dtype=torch.float32,
                      device=device)
    return render_dpges(params[0], params[1], camera.viewmat(device), camera.K_tensor(device), camera.width,
                        camera.height, bg, options)


def look_at_point(cameras: list) -> np.ndarray:
    """(3,) the point closest to all the cameras' optical axes (least squares): what they look at."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in cameras:
        d = np.asarray(cam.R)[2]  # camera +z in world coordinates
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ np.asarray(cam.center)
    return np.linalg.lstsq(A, b, rcond=None)[0]


def camera_elevations(cameras: list) -> np.ndarray:
    """(N,) each camera's elevation in degrees above the scene's horizon: the angle between
    (centre - look_at_point) and the plane normal to the cameras' mean up (``mean_up``)."""
    from .model import mean_up

    rel = np.stack([np.asarray(c.center) for c in cameras]) - look_at_point(cameras)
    up = mean_up(cameras)
    s = (rel @ up) / np.maximum(np.linalg.norm(rel, axis=1), 1e-12)
    return np.degrees(np.arcsin(np.clip(s, -1.0, 1.0)))


def orbit_cameras(cameras: list, n: int) -> list:
    """``n`` cameras on a circle around the point the reference cameras look at, at their mean
    distance and elevation, keeping their intrinsics (a smooth path for videos and popping tests)."""
    from dpges.data.camera import Camera

    centres = np.stack([c.center for c in cameras])
    target = look_at_point(cameras)
    from .model import mean_up

    up = mean_up(cameras)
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


def interpolated_path(cameras: list, n_between: int) -> list:
    """A smooth path through ``cameras`` in the order given (METHOD.md §12-A11: "interpolating
    consecutive test poses"), for the popping benchmark.

    Every camera is a key frame; between keys a and b, ``n_between`` frames at s = j / (n_between
    + 1), j = 1..n_between, have the camera-to-world rotation R(s) = slerp(R_a^T, R_b^T, s)^T
    (scipy ``Slerp``: the shortest rotation) and the centre C(s) = (1 - s) C_a + s C_b.  All
    frames take the intrinsics, size, near/far and background of the first camera; key frames
    keep their own pose.  Returns (P - 1)(n_between + 1) + 1 cameras for P >= 2 keys, named
    ``path_0000``, ``path_0001``, ...
    """
    from dataclasses import replace

    from scipy.spatial.transform import Rotation, Slerp

    if len(cameras) < 2:
        raise ValueError(f"interpolated_path needs at least 2 cameras, got {len(cameras)}")
    if int(n_between) != n_between or n_between < 0:
        raise ValueError(f"n_between must be an integer >= 0, got {n_between}")
    n_between = int(n_between)
    ref = cameras[0]
    keys_c2w = Rotation.from_matrix(np.stack([np.asarray(c.R).T for c in cameras]))
    slerp = Slerp(np.arange(len(cameras), dtype=np.float64), keys_c2w)
    out = []

    def add(R, centre):
        R = np.asarray(R, dtype=np.float64)
        out.append(replace(ref, R=R, t=-R @ centre, image_name=f"path_{len(out):04d}", meta={}))

    for a in range(len(cameras) - 1):
        add(cameras[a].R, cameras[a].center)
        ca, cb = cameras[a].center, cameras[a + 1].center
        for j in range(1, n_between + 1):
            s = j / (n_between + 1)
            add(slerp([a + s]).as_matrix()[0].T, (1.0 - s) * ca + s * cb)
    add(cameras[-1].R, cameras[-1].center)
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


def model_orbit(centre: np.ndarray, radius: float, n: int, width: int, height: int, fov_deg: float = 50.0,
                background=(0.0, 0.0, 0.0)) -> list:
    """``n`` cameras on a circle around a bounding sphere (for a model opened without its dataset):
    30 degrees above the sphere's equator (world +z up, GES/NeRF-Synthetic convention), at the
    distance where the sphere fills the vertical field of view."""
    from dpges.data.camera import Camera

    f = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
    dist = max(radius, 1e-3) / math.sin(math.radians(fov_deg) / 2) * 1.1
    up = np.array([0.0, 0.0, 1.0])
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        e = math.radians(30.0)
        eye = centre + dist * np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)])
        out.append(Camera.look_at(eye, centre, up, f, f, width / 2, height / 2, width, height,
                                  background=tuple(background), image_name=f"orbit_{i:04d}"))
    return out


def model_bounds(model: Model) -> tuple[np.ndarray, float]:
    """Centre and radius of the primitives' centres (robust: the 1st-99th percentile box)."""
    pts = [p.means.detach().cpu().numpy() for p in (model.surfels, model.gaussians) if len(p)]
    pts = np.concatenate(pts, 0)
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    return 0.5 * (lo + hi), float(np.linalg.norm(hi - lo) / 2)


OUTPUT_KINDS = {".gif": "GIF", ".mp4": "MP4", "": "PNG folder"}

#: ``--maps`` names (Fig. 14 of the paper: the surfel / Gaussian decomposition).
MAP_KINDS = ("rgb", "depth", "normal", "surfels", "gaussians", "transmittance")

#: A pixel has surfel depth / normal where the surfels cover it: 1 - T_K > this (as L_geo, METHOD.md §7).
COVERED = 0.5


def render_maps(out) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The ``--maps`` of one RenderOutput (rendered with ``return_maps``): name -> (readable uint8
    image (H,W,3), raw float32 array).

    * rgb: C; surfels: C_s / (1 + W_G); gaussians: C_G / (1 + W_G) (they sum to C, W_s = 1);
    * transmittance: image T_K (grey), raw T_0..T_K (H,W,K+1);
    * depth: D_s where 1 - T_K > 0.5, else 0 (raw); image grey, near bright, scaled between the
      1st and 99th percentiles of the covered pixels, black where uncovered;
    * normal: unit N_s (world) where covered, else 0 (raw); image (n + 1) / 2, white where uncovered.
    """
    p, sp = out.peel, out.splat
    norm = (1.0 + sp.weight)[..., None]
    res = {"rgb": out.color, "surfels": p.color / norm, "gaussians": sp.color / norm}
    maps = {k: (to_uint8(v), v.detach().float().cpu().numpy()) for k, v in res.items()}
    T = p.trans.detach().float().cpu().numpy()
    t_last = T[..., -1]
    maps["transmittance"] = (np.repeat(to_uint8(torch.from_numpy(t_last))[..., None], 3, -1), T)
    cov = (1.0 - t_last) > COVERED
    d = np.where(cov, p.depth.detach().float().cpu().numpy(), 0.0).astype(np.float32)
    img = np.zeros(d.shape, dtype=np.float32)
    if cov.any():
        lo, hi = np.percentile(d[cov], [1, 99])
        img = np.where(cov, 1.0 - np.clip((d - lo) / max(hi - lo, 1e-12), 0, 1) * 0.8, 0.0)
    maps["depth"] = (np.repeat((img * 255 + 0.5).astype(np.uint8)[..., None], 3, -1), d)
    n = torch.nn.functional.normalize(p.normal.detach().float(), dim=-1).cpu().numpy()
    n = np.where(cov[..., None], n, 0.0).astype(np.float32)
    nimg = np.where(cov[..., None], (n + 1) * 0.5, 1.0)
    maps["normal"] = ((np.clip(nimg, 0, 1) * 255 + 0.5).astype(np.uint8), n)
    return maps


def save_npy(path: Path, arr: np.ndarray) -> None:
    import io

    from dpges.atomic import atomic_write_bytes

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    atomic_write_bytes(Path(path), buf.getvalue())


@dataclass
class RenderConfig(ReaderOverrides):
    """Render a trained model (a run folder or a model.ply) from the dataset's test or train
    cameras, or along an orbit around them, to PNG frames, a GIF or an MP4.  --renderer gl
    uses the real-time OpenGL renderer (headless EGL), dpges the differentiable one."""

    model: Path = field(metadata={"exists": True})
    """model.ply or a training run folder."""
    out: Path
    """Output: a folder for PNG frames (no extension), or a .gif / .mp4 file."""
    cameras: Literal["orbit", "test", "train"] = "orbit"
    """Which cameras: an orbit around the scene, or the dataset's test/train views."""
    data: Optional[Path] = field(default=None, metadata={"exists": True})
    """Dataset folder for the cameras (default: the one the run was trained on; an orbit around
    the model when there is none)."""
    frames: int = field(default=60, metadata={"min": 1, "max": 100_000})
    """Number of orbit frames."""
    fps: int = field(default=20, metadata={"min": 1, "max": 240})
    """Frame rate of GIF/MP4 output."""
    renderer: Literal["dpges", "gl"] = "dpges"
    """dpges: the differentiable training renderer (C++ on CPU); gl: the real-time OpenGL renderer."""
    width: int = field(default=800, metadata={"min": 1, "max": 16384})
    """Image width of an orbit made without a dataset."""
    height: int = field(default=600, metadata={"min": 1, "max": 16384})
    """Image height of an orbit made without a dataset."""
    backend: Literal["auto", "cpp", "torch"] = "auto"
    """Rasterizer implementation of the dpges renderer."""
    maps: str = "rgb"
    """Comma-separated maps to write (dpges renderer, PNG folder): rgb, depth (surfel depth D_s),
    normal (surfel normal N_s), surfels (C_s/(W_s+W_G)), gaussians (C_G/(W_s+W_G)), transmittance
    (T_K).  With more than rgb, each map goes to OUT/<map>/ as <frame>.png plus the raw <frame>.npy."""

    def map_list(self) -> list[str]:
        names = [m.strip() for m in str(self.maps).split(",") if m.strip()]
        bad = [m for m in names if m not in MAP_KINDS]
        if not names or bad:
            raise ValueError(f"--maps {self.maps!r}: unknown map {', '.join(bad) or '(none given)'}; choose from "
                             + ", ".join(MAP_KINDS))
        return list(dict.fromkeys(names))

    def validate(self) -> None:
        for name, lo in (("frames", 1), ("fps", 1), ("width", 1), ("height", 1)):
            v = getattr(self, name)
            if v < lo:
                raise ValueError(f"--{name} must be >= {lo}, got {v}")
        suffix = Path(self.out).suffix.lower()
        if self.map_list() != ["rgb"]:
            if suffix:
                raise ValueError(f"{self.out}: --maps {self.maps} writes a folder of PNG + .npy files per map; give "
                                 "a path without extension")
            if self.renderer != "dpges":
                raise ValueError("--maps other than rgb come from the dpges renderer; drop --renderer gl")
        if suffix not in OUTPUT_KINDS:
            raise ValueError(f"{self.out}: unsupported output type {suffix!r}; write a .gif, an .mp4, or a folder "
                             "of PNGs (a path without extension)")
        if Path(self.out).exists() and suffix == "" and not Path(self.out).is_dir():
            raise ValueError(f"{self.out} is a file; PNG frames go into a folder: choose another path")
        if suffix == ".mp4":
            try:
                import imageio_ffmpeg  # noqa: F401
            except ImportError:
                raise ValueError(f"{self.out}: MP4 output needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                                 "or write a .gif") from None


def render_cameras(cfg: RenderConfig, opened) -> tuple[list, tuple]:
    """The cameras of ``dpges render`` and the background to render over."""
    run_cfg = opened.run_config
    data_path = cfg.data or run_cfg.get("data")
    bg = opened.settings.background
    if cfg.background is not None:
        from dpges.data.dataset import parse_background

        bg = parse_background(cfg.background, "black")
    if data_path is None or (cfg.data is None and not Path(data_path).exists() and cfg.cameras == "orbit"):
        if cfg.cameras != "orbit":
            raise FileNotFoundError(f"--cameras {cfg.cameras} needs the dataset: pass --data DATASET_FOLDER")
        centre, radius = model_bounds(opened.model)
        bg = bg or (0.0, 0.0, 0.0)
        return model_orbit(centre, radius, cfg.frames, cfg.width, cfg.height, background=bg), bg
    data = opened.dataset(cfg.data, overrides=cfg)
    views = data.test if cfg.cameras == "test" else data.train
    if not views:
        raise ValueError(f"{data_path} has no {cfg.cameras} views")
    cams = [v.camera for v in views] if cfg.cameras != "orbit" else orbit_cameras([v.camera for v in data.train],
                                                                                    cfg.frames)
    return cams, tuple(data.background) if bg is None else bg


def frame_renderer(opened, renderer: str, backend: str = "auto"):
    """camera, background -> (H, W, 3) float32 torch image (not clamped), with the chosen renderer."""
    if opened.settings.kind != "dpges":  # a sorted baseline (3dgs / 2dgs mode): its own renderer
        if renderer == "gl":
            opened.require_dpges("the OpenGL renderer (--renderer gl)")
        from .rgbd import rgbd_renderer

        rgbd = rgbd_renderer(opened, backend)
        return lambda cam, bg: rgbd(cam, bg)[0]
    if renderer == "gl":
        from .gl import GLRenderer

        from .gl import gl_info

        gl = GLRenderer(opened.model, opened.settings)

        def draw(cam, bg):
            return torch.from_numpy(gl.render(cam, background=bg))

        draw.gl_info = gl_info(gl.ctx)
        return draw
    params = model_params(opened.model, "cpu")
    opts = options_from_settings(opened.settings, backend)
    return lambda cam, bg: render_view(params, cam, opts, background=bg).color


def run_render(cfg: RenderConfig) -> int:
    from tqdm import tqdm

    from .model import open_model

    from dpges.atomic import check_writable

    cfg.validate()
    out = Path(cfg.out)
    check_writable(out if out.suffix == "" else out.parent)  # before any frame is rendered
    opened = open_model(cfg.model)
    cams, bg = render_cameras(cfg, opened)
    kinds = cfg.map_list()
    if kinds != ["rgb"]:
        opened.require_dpges("--maps (the surfel/Gaussian decomposition)")
        return _run_render_maps(cfg, opened, cams, bg, kinds)
    draw = frame_renderer(opened, cfg.renderer, cfg.backend)
    frames = [to_uint8(draw(cam, bg)) for cam in tqdm(cams, desc=f"render ({cfg.renderer})", unit="frame", file=sys.stderr)]
    out = Path(cfg.out)
    if out.suffix.lower() in (".gif", ".mp4"):
        import imageio.v3 as iio

        import os

        out.parent.mkdir(parents=True, exist_ok=True)
        # the writers pick the format from the suffix, so the temp name keeps it; the pid in the
        # name lets the next run's clean-up tell a dead writer's leftover from a live one
        from dpges.atomic import remove_stale_temps

        remove_stale_temps(out.parent)
        tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp{out.suffix}")
        try:
            if out.suffix.lower() == ".gif":
                iio.imwrite(tmp, np.stack(frames), duration=1000.0 / cfg.fps, loop=0)
            else:
                iio.imwrite(tmp, np.stack(frames), fps=cfg.fps)
            tmp.replace(out)
        finally:
            tmp.unlink(missing_ok=True)
    else:
        out.mkdir(parents=True, exist_ok=True)
        for cam, f in zip(cams, frames):
            save_png(out / f"{Path(cam.image_name or 'frame').stem}.png", f)
    print(f"wrote {len(frames)} frames ({cfg.renderer} renderer) to {out}")
    return 0


def _run_render_maps(cfg: RenderConfig, opened, cams, bg, kinds: list[str]) -> int:
    from tqdm import tqdm

    params = model_params(opened.model, "cpu")
    opts = options_from_settings(opened.settings, cfg.backend)
    opts.return_maps = True
    out = Path(cfg.out)
    for cam in tqdm(cams, desc="render (maps)", unit="frame", file=sys.stderr):
        maps = render_maps(render_view(params, cam, opts, background=bg))
        stem = Path(cam.image_name or "frame").stem
        for k in kinds:
            img, raw = maps[k]
            save_png(out / k / f"{stem}.png", img)
            save_npy(out / k / f"{stem}.npy", raw)
    print(f"wrote {len(cams)} frames of {', '.join(kinds)} (PNG + .npy) to {out}/<map>/")
    return 0
