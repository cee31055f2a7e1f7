"""``dpges bench fps``: frames per second of the real-time OpenGL renderer for one model.

What is timed (:func:`fps_benchmark`)
-------------------------------------
One :class:`~dpges.render.gl.GLRenderer` per model, offscreen (no readback), for these
configurations of the same primitives:

* ``K=1`` .. ``K=4``: K peeled surfel layers, w = the model's own rim weight;
* ``ges``: GES's renderer, K = 1 and w = 255 (opaque discs), the baseline the paper compares
  with (472 vs 675 FPS on an RTX 4090, FPS(K=3) / FPS(GES) = 0.70).

Resolutions: always 1920x1080 (:data:`FPS_SIZE`, the paper's protocol); also the dataset's own
resolution when the run's dataset is there.  Cameras: the dataset's test views (intrinsics
rescaled to 1920x1080 with :meth:`Camera.resized` for the 1080p row), an orbit around the model
(``--cameras orbit``, or when the dataset is not available), or the cameras of a GES matrices
file (``--matrices``).  ``--views`` caps the number of cameras.

Protocol, per resolution: one warm-up frame per configuration (shader compile / JIT), then
``--rounds`` rounds over all cameras, the configurations interleaved (round, camera,
configuration) so that whatever else runs on the machine weighs on all of them alike.  Every
frame is drawn with ``timing=True`` and followed by ``ctx.finish()``; it yields

* GPU time: the sum of the four passes' GL_TIME_ELAPSED queries (peel passes, blend = the pass
  writing C_s, the packed DT texture and d_cull, Gaussian pass, display), when the driver has
  timer queries.  moderngl reads the result as a 32-bit unsigned integer of nanoseconds: a pass
  longer than 4.295 s saturates at 2^32 - 1; such frames are counted and left out;
* wall time: from before ``draw`` to after ``finish``.

FPS = 1000 / median frame ms (the mean is stored too; GES's own eval reports 1000 / mean ms).
The JSON records the load average and, from ``/proc/stat``, the share of the CPUs other
processes used while timing (``host.cpu_while_timing.other_cpu_fraction``): on a CPU rasteriser
(Mesa llvmpipe) anything else running slows the "GPU".
The headline FPS is the GPU one when every timed frame had valid timer results, else the wall
one (the JSON says which).

DT-read probe: the same Gaussian pass with no surfels drawn (``mode="gaussians"``: every
Gaussian fragment passes the depth test and T = 1) at K = 1 (the shader compiles the DT fetch
out), K = 3 (one RGBA32F texelFetch per fragment) and K = 4 (two), one round.  Same fragments,
same blending: the differences are the cost of the DT texture reads alone.  (Comparing the
model's K = 1 and K = 3 Gaussian passes at the same w also changes which Gaussians the depth
test culls, so it mixes fill and reads; both numbers are reported.)

GES matrices files (``--matrices``, :func:`read_matrices`, :func:`write_matrices`)
---------------------------------------------------------------------------------
The format GES's ``gl_eval.py`` writes (``temp.txt``) and its ``ges_viewer`` ``eval`` program
reads: plain text, whitespace separated numbers, per camera two lines of 16 numbers:

1. ``view.projection_matrix.flatten()``: 3DGS's projection P (``getProjectionMatrix``) as 3DGS
   stores it, transposed, flattened row-major, i.e. P in column-major order;
2. ``view.world_view_transform.flatten()``: the world->camera matrix V = [[R, t], [0, 1]]
   transposed, flattened row-major (V column-major; the translation is numbers 13-15).

3DGS conventions: V maps world to camera with COLMAP/OpenCV axes (+x right, +y down, +z
forward), which is dpges's ``Camera.R, t``.  P = [[2n/(r-l), 0, (r+l)/(r-l), 0], [0, 2n/(t-b),
(t+b)/(t-b), 0], [0, 0, f/(f-n), -f n/(f-n)], [0, 0, 1, 0]], so P[0,0] = 1 / tan(fovx/2) for a
centred frustum.  The image size is not in the file (GES's eval takes W H on its command line,
``./eval 4 W H r g b model.ply temp.txt out_dir``), so the reader takes it:

* fx = W P[0,0] / 2, fy = H P[1,1] / 2;
* cx = W (1 + P[0,2]) / 2, cy = H (1 + P[1,2]) / 2 (the centre when P[0,2] = P[1,2] = 0, as
  3DGS writes); this is the GL viewport mapping with pixel centres at i + 0.5, dpges's
  convention, and GES's GL viewer's;
* near n = -P[2,3] / P[2,2], far f = n P[2,2] / (P[2,2] - 1) (3DGS: 0.01 and 100) go to
  ``Camera.near/far``; no renderer of dpges uses them.

The reader checks P[3] = (0, 0, 1, 0), V[3] = (0, 0, 0, 1) and no skew, and names the camera and
the numbers when a file does not follow this layout (e.g. an untransposed matrix).
:func:`write_matrices` writes the same layout (17 significant digits), so the same cameras can
be timed by GES's eval and by ``dpges bench fps --matrices``.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "FPS_SIZE",
    "FrameConfig",
    "fps_configs",
    "read_matrices",
    "write_matrices",
    "load_matrices",
    "camera_from_matrices",
    "camera_to_matrices",
    "time_configs",
    "time_frames",
    "fps_benchmark",
    "format_table",
    "run_fps",
    "procedural_model",
    "PROCEDURAL_MODEL_DESCRIPTION",
]

FPS_SIZE = (1920, 1080)
"""The protocol's resolution (W, H): the paper's FPS are at 1080p."""

PASSES = ("peel", "blend", "gaussian", "display")
"""The renderer's passes, as :class:`~dpges.render.gl.FrameTiming` names them."""

TIMER_LIMIT_MS = (2**32 - 1) / 1e6
"""moderngl reads GL_TIME_ELAPSED as a 32-bit unsigned integer: results saturate here."""

PAPER_RATIO = 472.0 / 675.0
"""FPS(DP-GES, K = 3) / FPS(GES) on an RTX 4090 at 1080p, Mip-NeRF360 (the paper)."""

TARGET_RATIO = 0.80
"""The ratio this implementation aims for."""


# --------------------------------------------------------------------------------------
# configurations
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameConfig:
    """One renderer configuration that is timed."""

    name: str
    num_layers: int
    rim_weight: float
    mode: str = "all"


def fps_configs(rim_weight: float) -> list[FrameConfig]:
    """K = 1..4 at the model's w, then GES mode (K = 1, w = 255)."""
    from dpges.kernels.constants import GES_RIM_WEIGHT

    return [FrameConfig(f"K={k}", k, float(rim_weight)) for k in range(1, 5)] + [
        FrameConfig("ges", 1, float(GES_RIM_WEIGHT))]


def probe_configs(rim_weight: float) -> list[FrameConfig]:
    """The DT-read probe: Gaussians only (no surfels drawn), K = 1 (no DT fetch), 3 (one), 4 (two)."""
    return [FrameConfig(f"gaussians K={k}", k, float(rim_weight), "gaussians") for k in (1, 3, 4)]


# --------------------------------------------------------------------------------------
# GES matrices files
# --------------------------------------------------------------------------------------


def camera_to_matrices(camera, *, znear: float | None = None, zfar: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(P, V): 3DGS's projection matrix and world->camera matrix of ``camera``, both
    untransposed (4, 4) float64 (the file holds their transposes, module docstring).
    near/far: default the camera's own."""
    n = float(camera.near if znear is None else znear)
    f = float(camera.far if zfar is None else zfar)
    if not 0 < n < f:
        raise ValueError(f"camera_to_matrices: need 0 < near < far, got {n}, {f}")
    W, H = camera.width, camera.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * camera.fx / W
    P[1, 1] = 2.0 * camera.fy / H
    P[0, 2] = 2.0 * camera.cx / W - 1.0
    P[1, 2] = 2.0 * camera.cy / H - 1.0
    P[2, 2] = f / (f - n)
    P[2, 3] = -(f * n) / (f - n)
    P[3, 2] = 1.0
    return P, camera.world_to_camera()


def camera_from_matrices(P: np.ndarray, V: np.ndarray, width: int, height: int, *, name: str = "",
                         where: str = "matrices") -> "Camera":  # noqa: F821
    """A dpges Camera from 3DGS's untransposed (P, V) at ``width x height`` (module docstring)."""
    from dpges.data.camera import Camera

    P = np.asarray(P, dtype=np.float64).reshape(4, 4)
    V = np.asarray(V, dtype=np.float64).reshape(4, 4)
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(V))):
        raise ValueError(f"{where}: non-finite numbers")
    tol = 1e-5
    if np.max(np.abs(P[3] - [0.0, 0.0, 1.0, 0.0])) > tol:
        raise ValueError(f"{where}: the projection's last row is {P[3].round(6).tolist()}, not (0, 0, 1, 0): not a "
                         "3DGS projection_matrix written transposed as 3DGS stores it")
    if np.max(np.abs(V[3] - [0.0, 0.0, 0.0, 1.0])) > tol:
        raise ValueError(f"{where}: the view matrix's last row is {V[3].round(6).tolist()}, not (0, 0, 0, 1): "
                         "not a 3DGS world_view_transform written transposed as 3DGS stores it")
    if abs(P[0, 1]) > tol or abs(P[1, 0]) > tol or abs(P[0, 3]) > tol or abs(P[1, 3]) > tol:
        raise ValueError(f"{where}: the projection has skew or shift terms {P[:2].round(6).tolist()}; "
                         "expected 3DGS's getProjectionMatrix")
    if not (P[0, 0] > 0 and P[1, 1] > 0):
        raise ValueError(f"{where}: P[0,0] = {P[0, 0]:g} and P[1,1] = {P[1, 1]:g} must be > 0 (1 / tan(fov / 2))")
    near = far = None
    if P[2, 2] > 1.0 and P[2, 3] < 0:
        near = -P[2, 3] / P[2, 2]
        far = near * P[2, 2] / (P[2, 2] - 1.0)
    kw = {}
    if near is not None and math.isfinite(far) and 0 < near < far:
        kw = {"near": near, "far": far}
    try:
        return Camera(R=V[:3, :3], t=V[:3, 3], fx=0.5 * width * P[0, 0], fy=0.5 * height * P[1, 1],
                      cx=0.5 * width * (1.0 + P[0, 2]), cy=0.5 * height * (1.0 + P[1, 2]), width=int(width),
                      height=int(height), image_name=name, **kw)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_matrices(path: str | os.PathLike) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (P, V) pairs of a GES matrices file, untransposed; ValueError naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except IsADirectoryError:
        raise ValueError(f"--matrices {path}: is a folder, not a matrices file") from None
    except FileNotFoundError:
        raise ValueError(f"--matrices {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--matrices {path}: cannot be read ({exc.__class__.__name__}: {exc})") from None
    tokens = text.split()
    try:
        nums = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as exc:
        raise ValueError(f"--matrices {path}: not a list of numbers ({exc})") from None
    if len(nums) == 0:
        raise ValueError(f"--matrices {path}: empty; expected per camera 16 projection + 16 view numbers")
    if len(nums) % 32:
        raise ValueError(f"--matrices {path}: {len(nums)} numbers is not a multiple of 32 (per camera: the 16 "
                         "numbers of the projection matrix, then the 16 of the view matrix)")
    out = []
    for i in range(len(nums) // 32):
        block = nums[32 * i:32 * (i + 1)]
        # the file holds the transposes flattened row-major: reshape then transpose back
        out.append((block[:16].reshape(4, 4).T.copy(), block[16:].reshape(4, 4).T.copy()))
    return out


def read_matrices(path: str | os.PathLike, width: int = FPS_SIZE[0], height: int = FPS_SIZE[1]) -> list:
    """The cameras of a GES matrices file at ``width x height`` (module docstring)."""
    pairs = load_matrices(path)
    return [camera_from_matrices(P, V, width, height, name=f"camera_{i:04d}",
                                 where=f"--matrices {path}, camera {i}") for i, (P, V) in enumerate(pairs)]


def write_matrices(cameras: Iterable, path: str | os.PathLike, *, znear: float | None = None,
                   zfar: float | None = None) -> Path:
    """Write ``cameras`` in GES's matrices format (module docstring), atomically.  The image size
    is not recorded: read back with the same width and height (GES's eval: on its command line)."""
    from dpges.atomic import atomic_write_bytes

    lines = []
    for cam in cameras:
        P, V = camera_to_matrices(cam, znear=znear, zfar=zfar)
        for M in (P, V):
            lines.append(" ".join(repr(float(x)) for x in M.T.reshape(-1)))
    if not lines:
        raise ValueError("write_matrices: no cameras")
    path = Path(path)
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path


# --------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------


def _stats(values: Sequence[float]) -> dict | None:
    if not values:
        return None
    return {"median_ms": statistics.median(values), "mean_ms": statistics.fmean(values), "min_ms": min(values),
            "max_ms": max(values), "frames": len(values)}


def _fps(ms: float | None) -> float | None:
    return None if ms is None or not ms > 0 else 1000.0 / ms


class _Samples:
    """The timings of one configuration as frames come in."""

    def __init__(self, config: FrameConfig):
        self.config = config
        self.wall: list[float] = []
        self.per_pass: dict[str, list[float]] = {p: [] for p in PASSES}
        self.total: list[float] = []
        self.saturated = 0
        self.no_timer = 0

    def add(self, wall_ms: float, timing) -> None:
        self.wall.append(wall_ms)
        parts = None if timing is None else [getattr(timing, f"{p}_ms") for p in PASSES]
        if parts is None or any(v is None for v in parts):
            self.no_timer += 1
        elif any(v >= TIMER_LIMIT_MS - 1e-6 for v in parts):
            self.saturated += 1
        else:
            for p, v in zip(PASSES, parts):
                self.per_pass[p].append(v)
            self.total.append(sum(parts))

    def result(self) -> dict:
        c = self.config
        gpu = None
        if self.total:
            gpu = _stats(self.total)
            gpu["fps_median"] = _fps(gpu["median_ms"])
            gpu["fps_mean"] = _fps(gpu["mean_ms"])
            gpu["passes"] = {p: {"median_ms": statistics.median(v), "mean_ms": statistics.fmean(v)}
                             for p, v in self.per_pass.items()}
        w = _stats(self.wall)
        w["fps_median"] = _fps(w["median_ms"])
        w["fps_mean"] = _fps(w["mean_ms"])
        complete = gpu is not None and self.saturated == 0 and self.no_timer == 0
        return {
            "name": c.name, "num_layers": c.num_layers, "rim_weight": c.rim_weight, "mode": c.mode,
            "gpu": gpu, "wall": w, "timer_frames_saturated": self.saturated, "timer_frames_missing": self.no_timer,
            "fps": gpu["fps_median"] if complete else w["fps_median"],
            "fps_source": "gpu" if complete else "wall",
            "frame_ms_gpu": [round(v, 4) for v in self.total], "frame_ms_wall": [round(v, 4) for v in self.wall],
        }


def time_configs(renderer, cameras: Sequence, configs: Sequence[FrameConfig], *, rounds: int, background=None,
                 warmup: bool = True) -> list[dict]:
    """Time ``rounds`` rounds over ``cameras`` for each configuration (module docstring).

    The configurations are interleaved (round, camera, configuration), so a change in what else
    runs on the machine affects them all alike: the ratios between them are what is robust.
    """
    def kw(c: FrameConfig) -> dict:
        return dict(num_layers=c.num_layers, rim_weight=c.rim_weight, mode=c.mode, background=background,
                    timing=True)

    if warmup:
        for c in configs:
            renderer.draw(cameras[0], **kw(c))
            renderer.finish()
    samples = [_Samples(c) for c in configs]
    for _ in range(rounds):
        for cam in cameras:
            for s in samples:
                t0 = time.perf_counter()
                renderer.draw(cam, **kw(s.config))
                renderer.finish()
                s.add((time.perf_counter() - t0) * 1e3, renderer.timing)
    return [s.result() for s in samples]


def time_frames(renderer, cameras: Sequence, config: FrameConfig, *, rounds: int, background=None,
                warmup: bool = True) -> dict:
    """:func:`time_configs` for one configuration."""
    return time_configs(renderer, cameras, [config], rounds=rounds, background=background, warmup=warmup)[0]


class CpuMeter:
    """CPU time the rest of the machine used while we measured (Linux ``/proc/stat``): busy
    jiffies of all CPUs minus this process's own CPU time, as a fraction of the CPUs' capacity."""

    def __init__(self):
        self.start = self._read()

    @staticmethod
    def _read():
        try:
            with open("/proc/stat") as f:
                vals = [int(x) for x in f.readline().split()[1:]]
            hz = os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError):
            return None
        idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
        t = os.times()
        return (sum(vals) - idle) / hz, t.user + t.system, time.monotonic()

    def result(self) -> dict | None:
        end = self._read()
        if self.start is None or end is None:
            return None
        busy, own, wall = (b - a for a, b in zip(self.start, end))
        cpus = os.cpu_count() or 1
        cap = max(wall * cpus, 1e-9)
        return {"seconds": round(wall, 2), "own_cpu_fraction": round(own / cap, 3),
                "other_cpu_fraction": round(max(busy - own, 0.0) / cap, 3)}


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or not b > 0 else a / b


def _analyse(rows: list[dict], model_k: int) -> dict:
    """Ratios, the dominant pass and the DT-read split of one resolution's rows."""
    by = {r["name"]: r for r in rows}
    k3, ges = by.get("K=3"), by.get("ges")
    out: dict = {}
    if k3 and ges:
        out["ratio_k3_over_ges"] = {
            "fps": _ratio(k3["fps"], ges["fps"]),
            "gpu_median": _ratio(*(_fps(r["gpu"]["median_ms"]) if r["gpu"] else None for r in (k3, ges))),
            "gpu_mean": _ratio(*(_fps(r["gpu"]["mean_ms"]) if r["gpu"] else None for r in (k3, ges))),
            "wall_median": _ratio(k3["wall"]["fps_median"], ges["wall"]["fps_median"]),
            "wall_mean": _ratio(k3["wall"]["fps_mean"], ges["wall"]["fps_mean"]),
            "source": "gpu" if k3["fps_source"] == ges["fps_source"] == "gpu" else "wall",
            "paper": PAPER_RATIO, "target": TARGET_RATIO,
        }
    if k3 and ges and k3["gpu"] and ges["gpu"]:
        diff = {p: k3["gpu"]["passes"][p]["median_ms"] - ges["gpu"]["passes"][p]["median_ms"] for p in PASSES}
        tot = sum(diff.values())
        out["k3_minus_ges_ms"] = {"passes": diff, "total": tot,
                                  "share": {p: (v / tot if tot > 0 else None) for p, v in diff.items()}}
    dominant = {}
    for r in rows:
        if r["gpu"]:
            passes = {p: v["median_ms"] for p, v in r["gpu"]["passes"].items()}
            tot = sum(passes.values())
            share = {p: (v / tot if tot > 0 else None) for p, v in passes.items()}
            top = max(passes, key=passes.get)
            dominant[r["name"]] = {"pass": top, "share": share}
    out["dominant_pass"] = dominant
    # Gaussian pass: K = 1 (no DT fetch) vs K = 2, 3 at the same w (culling differs, see the docstring)
    k1 = by.get("K=1")
    if k1 and k1["gpu"]:
        g1 = k1["gpu"]["passes"]["gaussian"]["median_ms"]
        split = {"K=1_gaussian_ms": g1}
        for name in ("K=2", "K=3", "K=4"):
            r = by.get(name)
            if r and r["gpu"]:
                split[f"{name}_gaussian_ms"] = r["gpu"]["passes"]["gaussian"]["median_ms"]
                split[f"{name}_minus_K=1_ms"] = split[f"{name}_gaussian_ms"] - g1
        out["gaussian_pass_vs_K1"] = split
    probe = [r for r in rows if r["mode"] == "gaussians"]
    if probe and all(r["gpu"] for r in probe):
        base = probe[0]["gpu"]["passes"]["gaussian"]["median_ms"]
        out["dt_read_probe"] = {
            r["name"]: {"gaussian_ms": r["gpu"]["passes"]["gaussian"]["median_ms"],
                        "extra_ms": r["gpu"]["passes"]["gaussian"]["median_ms"] - base,
                        "extra_fraction": (r["gpu"]["passes"]["gaussian"]["median_ms"] / base - 1.0) if base > 0
                        else None} for r in probe}
    out["model_num_layers"] = model_k
    return out


# --------------------------------------------------------------------------------------
# cameras of a run
# --------------------------------------------------------------------------------------


def _dataset_cameras(opened, which: str, n: int) -> tuple[list | None, dict, str | None]:
    """(cameras at the dataset resolution or None, info, note): test views or an orbit around the
    train views, from the run's dataset when it is there."""
    run_cfg = opened.run_config
    data = run_cfg.get("data")
    if not data:
        return None, {}, "the run records no dataset"
    if not Path(data).exists():
        return None, {}, f"the run's dataset {data} is not there"
    from dpges.render.offline import orbit_cameras

    ds = opened.dataset(data)
    info = {"dataset": str(data), "background": list(ds.background)}
    if which == "test":
        if not ds.test:
            return None, info, f"the dataset {data} has no test views"
        cams = [v.camera for v in ds.test[:n]]
        info.update(source="test", available=len(ds.test))
    else:
        if not ds.train:
            return None, info, f"the dataset {data} has no train views to orbit"
        cams = orbit_cameras([v.camera for v in ds.train], n)
        info.update(source="orbit (around the dataset's train cameras)")
    return cams, info, None


def _camera_sets(cfg, opened) -> tuple[list[tuple[str, list]], dict, tuple]:
    """[(label, cameras)] per resolution ("protocol" = :data:`FPS_SIZE` first, then "dataset"), camera
    info, background."""
    W, H = FPS_SIZE
    bg = opened.settings.background
    if cfg.matrices is not None:
        pairs = load_matrices(cfg.matrices)
        total = len(pairs)
        pairs = pairs[: cfg.views]
        info = {"source": "matrices", "file": str(cfg.matrices), "available": total}
        sets = [("protocol", [camera_from_matrices(P, V, W, H, name=f"camera_{i:04d}",
                                                where=f"--matrices {cfg.matrices}, camera {i}")
                           for i, (P, V) in enumerate(pairs)])]
        native, dinfo, _ = _dataset_cameras(opened, "test", 1)
        if native:
            w, h = native[0].width, native[0].height
            if (w, h) != (W, H):
                sets.append(("dataset", [camera_from_matrices(P, V, w, h, name=f"camera_{i:04d}",
                                                              where=f"--matrices {cfg.matrices}, camera {i}")
                                         for i, (P, V) in enumerate(pairs)]))
            bg = bg or tuple(dinfo["background"])
        return sets, info, tuple(bg or (0.0, 0.0, 0.0))
    native, info, note = _dataset_cameras(opened, cfg.cameras, cfg.views)
    if native:
        sets = [("protocol", [c.resized(W, H) for c in native])]
        if (native[0].width, native[0].height) != (W, H):
            sets.append(("dataset", native))
        bg = bg or tuple(info["background"])
        return sets, info, tuple(bg)
    from dpges.render.offline import model_bounds, model_orbit

    if cfg.cameras == "test":
        print(f"dpges bench fps: {note}: timing an orbit around the model instead of the test views", file=sys.stderr)
    centre, radius = model_bounds(opened.model)
    bg = tuple(bg or (0.0, 0.0, 0.0))
    cams = model_orbit(centre, radius, cfg.views, W, H, background=bg)
    return [("protocol", cams)], {"source": "orbit (around the model)", "note": note}, bg


# --------------------------------------------------------------------------------------
# the benchmark
# --------------------------------------------------------------------------------------


def _validate(cfg) -> None:
    if cfg.model is None:
        raise ValueError("bench fps needs MODEL_OR_RUN: a model.ply or a training run folder "
                         "(dpges bench fps path/to/run)")
    for name in ("views", "rounds"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"--{name} must be an integer >= 1, got {v!r}")
    if cfg.matrices is not None:
        load_matrices(cfg.matrices)  # readable and well formed, before any work
    if cfg.out is not None and Path(cfg.out).is_dir():
        raise ValueError(f"--out {cfg.out} is a folder; give the JSON file to write "
                         f"(e.g. {Path(cfg.out) / 'fps.json'})")


def default_out(cfg, opened) -> Path:
    """RUN/bench/fps.json for a run folder, fps.json beside a model.ply."""
    if cfg.out is not None:
        return Path(cfg.out)
    p = Path(cfg.model)
    return p / "bench" / "fps.json" if p.is_dir() else opened.path.parent / "fps.json"


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def fps_benchmark(cfg, *, opened=None, extra: dict | None = None, progress: bool = True) -> dict:
    """Run the benchmark of ``cfg`` (a :class:`dpges.cli.bench.BenchConfig`); returns the JSON
    document (not written).  ``opened``: an already opened model; ``extra``: merged into the
    document (e.g. how a generated model was made)."""
    from dpges.render.gl import GLRenderer, gl_info
    from dpges.render.model import open_model

    _validate(cfg)
    if opened is None:
        opened = open_model(cfg.model)
    opened.require_dpges("the OpenGL FPS benchmark")
    sets, cam_info, bg = _camera_sets(cfg, opened)
    load_before = _loadavg()
    renderer = GLRenderer(opened.model, opened.settings)
    info = gl_info(renderer.ctx)
    s = opened.settings
    configs = fps_configs(s.rim_weight)
    probes = probe_configs(s.rim_weight) if opened.model.num_gaussians else []
    t_start = time.perf_counter()
    resolutions = []
    meter = CpuMeter()
    try:
        for label, cams in sets:
            size = f"{cams[0].width}x{cams[0].height}"
            if progress:
                print(f"fps: {size}: {', '.join(c.name for c in configs)} interleaved, {len(cams)} camera(s) x "
                      f"{cfg.rounds} round(s)", file=sys.stderr, flush=True)
            rows = time_configs(renderer, cams, configs, rounds=cfg.rounds, background=bg)
            if probes:
                if progress:
                    print(f"fps: {size}: DT-read probe ({', '.join(c.name for c in probes)}), {len(cams)} camera(s) "
                          "x 1 round", file=sys.stderr, flush=True)
                rows += time_configs(renderer, cams, probes, rounds=1, background=bg)
            resolutions.append({"label": label, "width": cams[0].width, "height": cams[0].height,
                                "cameras": len(cams), "configs": [r for r in rows if r["mode"] == "all"],
                                "dt_read_probe": [r for r in rows if r["mode"] != "all"],
                                "analysis": _analyse(rows, s.num_layers)})
    finally:
        renderer.release()
        renderer.ctx.release()  # the renderer made this context
    cpu = meter.result()
    timer = any(r["gpu"] for res in resolutions for r in res["configs"])
    saturated = sum(r["timer_frames_saturated"] for res in resolutions for r in res["configs"] + res["dt_read_probe"])
    m = opened.model
    doc = {
        "benchmark": "dpges bench fps",
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "model": {"path": str(opened.path), "surfels": m.num_surfels, "gaussians": m.num_gaussians,
                  "surfel_sh_degree": m.surfels.sh_degree, "surfel_sb_lobes": m.surfels.sb_lobes,
                  "gaussian_sh_degree": m.gaussians.sh_degree, "gaussian_sb_lobes": m.gaussians.sb_lobes,
                  "settings": {"num_layers": s.num_layers, "rim_weight": s.rim_weight, "near": s.near,
                               "cutoff": s.cutoff, "mip": s.mip, "clamp": s.clamp,
                               "background": list(s.background) if s.background else None},
                  "settings_source": opened.settings_source, "skipped_rows": opened.skipped, "generated": False},
        "gl": info,
        "timer_queries": timer,
        "timer_frames_saturated": saturated,
        "cameras": dict(cam_info, count=len(sets[0][1])),
        "rounds": cfg.rounds,
        "protocol": ("per resolution: 1 warm-up frame per configuration, then `rounds` rounds over the cameras, "
                     "configurations interleaved (round, camera, configuration); each frame draw(timing=True) + "
                     "ctx.finish(); GPU ms = sum of the 4 passes' GL_TIME_ELAPSED; "
                     "wall ms = draw + finish; FPS = 1000 / median ms (fps_mean = 1000 / mean ms); DT-read probe: "
                     "mode=gaussians (no surfels), 1 round"),
        "configs_doc": {"K=k": "k peeled surfel layers at the model's w", "ges": "GES mode: K = 1, w = 255",
                        "gaussians K=k": "DT-read probe: the Gaussian pass with no surfels drawn"},
        "resolutions": resolutions,
        "seconds": time.perf_counter() - t_start,
        "host": {"cpus": os.cpu_count(), "load_avg_before": load_before, "load_avg_after": _loadavg(),
                 "cpu_while_timing": cpu},
    }
    if extra:
        for k, v in extra.items():
            if k == "model" and isinstance(v, dict):
                doc["model"].update(v)
            else:
                doc[k] = v
    return doc


def _f(x: float | None, fmt: str = "8.1f") -> str:
    return " " * (int(fmt.split(".")[0]) - 1) + "-" if x is None else format(x, fmt)


def format_table(doc: dict) -> str:
    """The human summary of :func:`fps_benchmark`'s document."""
    m, gl = doc["model"], doc["gl"]
    lines = [f"{m['path']}: {m['surfels']} surfels + {m['gaussians']} Gaussians (model K = "
             f"{m['settings']['num_layers']}, w = {m['settings']['rim_weight']:g})",
             f"OpenGL: {gl['renderer']} | {gl['version']} | timer queries: "
             f"{'yes' if doc['timer_queries'] else 'no (wall time only)'}",
             f"cameras: {doc['cameras']['source']}, {doc['cameras']['count']}; {doc['rounds']} round(s); "
             f"load average before/after: {doc['host']['load_avg_before']} / {doc['host']['load_avg_after']}"
             + (f"; other processes used {100 * cpu['other_cpu_fraction']:.0f}% of the CPUs while timing"
                if (cpu := doc["host"].get("cpu_while_timing")) else "")]
    for res in doc["resolutions"]:
        lines.append("")
        lines.append(f"{res['width']}x{res['height']} ({res['label']}), median ms per frame; FPS = 1000 / median")
        lines.append(f"{'config':<11}{'K':>3}{'w':>6}{'FPS':>8}{'src':>5}{'gpu ms':>9}{'mean':>8}{'wall ms':>9}"
                     f"{'peel':>8}{'blend':>8}{'gauss':>8}{'disp':>8}")
        for r in res["configs"] + res["dt_read_probe"]:
            g = r["gpu"]
            p = g["passes"] if g else {}
            name = r["name"].replace("gaussians ", "G-only ")
            lines.append(f"{name:<11}{r['num_layers']:>3}{r['rim_weight']:>6g}{_f(r['fps'])}{r['fps_source']:>5}"
                         f"{_f(g and g['median_ms'], '9.1f')}{_f(g and g['mean_ms'])}"
                         f"{_f(r['wall']['median_ms'], '9.1f')}"
                         + "".join(_f(p[q]["median_ms"] if p else None) for q in PASSES))
        a = res["analysis"]
        rr = a.get("ratio_k3_over_ges")
        if rr:
            lines.append(f"FPS(K=3) / FPS(GES mode) = {_f(rr['fps'], '.3f')} ({rr['source']}; wall "
                         f"{_f(rr['wall_median'], '.3f')}); paper 472/675 = {PAPER_RATIO:.3f}, target >= "
                         f"{TARGET_RATIO:.2f}")
        kd = a.get("k3_minus_ges_ms")
        if kd:
            lines.append(f"K=3 - GES mode: {kd['total']:+.1f} ms = " + ", ".join(
                f"{p} {v:+.1f}" + (f" ({100 * kd['share'][p]:.0f}%)" if kd["share"][p] is not None else "")
                for p, v in kd["passes"].items()))
        dom = a.get("dominant_pass", {})
        if dom:
            bits = [f"{k}: {v['pass']} {100 * v['share'][v['pass']]:.0f}%" for k, v in dom.items()
                    if not k.startswith("gaussians")]
            lines.append("largest pass: " + ", ".join(bits))
        probe = a.get("dt_read_probe")
        if probe:
            bits = [f"{k.split()[-1]} {v['gaussian_ms']:.1f} ms ({100 * (v['extra_fraction'] or 0):+.0f}%)"
                    for k, v in probe.items()]
            lines.append("DT-read probe, Gaussian pass without surfels: " + ", ".join(bits))
    return "\n".join(lines)


def run_fps(cfg) -> int:
    """``dpges bench fps``: time the model, print the table, write the JSON (module docstring)."""
    from dpges.atomic import atomic_write_json, json_safe
    from dpges.render.model import open_model

    _validate(cfg)
    opened = open_model(cfg.model)
    out = default_out(cfg, opened)
    doc = fps_benchmark(cfg, opened=opened)
    print(format_table(doc))
    atomic_write_json(out, json_safe(doc))
    print(f"wrote {out}")
    return 0


# --------------------------------------------------------------------------------------
# a procedural model of a trained scene's size (benchmarks/fps.py, tests)
# --------------------------------------------------------------------------------------

PROCEDURAL_MODEL_DESCRIPTION = (
    "procedural object scene (dpges.eval.fps.procedural_model): a ground disc (r = 1.2, top side), two spheres "
    "(r = 0.45, 0.25) and a box (0.6, 5 faces) standing on it. Surfels tile these surfaces with stratified centres "
    "(jittered grids, a Fibonacci lattice on the spheres; count per shape by area, spacing h = sqrt(area / N)), "
    "oriented along the surface normal with a random spin, s_u = 0.32 h x U(0.9, 1.1), s_v = s_u x U(0.7, 1), so a "
    "w = 30 disc is opaque out to ~0.75 h and neighbouring supports (radius 3.33 s) overlap; eps = KNN16 median of "
    "2 (s_u + s_v) (dpges.scene.margin.compute_margin). Gaussians: centres uniform by area on the same surfaces, "
    "offset along the normal by N(0, (0.25 h)^2), two tangent axes with sigma log-uniform in [0.5, 3] px of the "
    "1080p orbit camera (x U(0.3, 1) for the second), normal axis 0.1-0.3 of the first, random spin, opacity "
    "U(0.05, 1), linear activation. Colours: SH degree 0 (base colour per shape + noise) plus 2 spherical-beta "
    "lobes (random directions, exponent 4 exp(U(-0.5, 1.5)), small lobe colours), as the full model. Render "
    "settings: K = 3, w = 30.")


def _frames_from_normals(nrm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 3, 3) rotations with columns (u, v, n), random spin about n."""
    a = np.where(np.abs(nrm[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(a, nrm)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(nrm, t1)
    phi = rng.uniform(0, 2 * np.pi, (len(nrm), 1))
    u = np.cos(phi) * t1 + np.sin(phi) * t2
    v = np.cross(nrm, u)
    return np.stack([u, v, nrm], 2)


def _quats(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(R).as_quat()
    return xyzw[:, [3, 0, 1, 2]]


class _Shapes:
    """The procedural scene's surfaces: area, stratified and random points with normals."""

    def __init__(self):
        c = math.cos(math.radians(30.0))
        s = math.sin(math.radians(30.0))
        self.box_R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.box_c = np.array([0.35, 0.35, 0.3])
        self.box_half = 0.3
        self.spheres = [(np.array([-0.35, -0.25, 0.45]), 0.45), (np.array([0.45, -0.5, 0.25]), 0.25)]
        self.ground_r = 1.2
        self.colours = {"ground": (0.45, 0.5, 0.4), "sphere0": (0.8, 0.3, 0.2), "sphere1": (0.2, 0.4, 0.8),
                        "box": (0.85, 0.75, 0.3)}

    def areas(self) -> dict[str, float]:
        a = {"ground": math.pi * self.ground_r**2}
        for i, (_, r) in enumerate(self.spheres):
            a[f"sphere{i}"] = 4 * math.pi * r**2
        a["box"] = 5 * (2 * self.box_half) ** 2
        return a

    def _ground(self, pts2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.concatenate([pts2, np.zeros((len(pts2), 1))], 1)
        return p, np.tile([0.0, 0.0, 1.0], (len(p), 1))

    def _box_face(self, uv: np.ndarray, face: int) -> tuple[np.ndarray, np.ndarray]:
        """uv in [-1, 1]^2 on face 0..4 (+x, -x, +y, -y, +z; no bottom)."""
        h = self.box_half
        axis, sign = [(0, 1), (0, -1), (1, 1), (1, -1), (2, 1)][face]
        others = [i for i in range(3) if i != axis]
        local = np.zeros((len(uv), 3))
        local[:, axis] = sign * h
        local[:, others[0]] = uv[:, 0] * h
        local[:, others[1]] = uv[:, 1] * h
        n = np.zeros((len(uv), 3))
        n[:, axis] = sign
        return local @ self.box_R.T + self.box_c, n @ self.box_R.T

    def stratified(self, name: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """About ``n`` well-spread points (jittered grids / Fibonacci lattice) with normals."""
        if name == "ground":
            side = 2 * self.ground_r
            m = max(1, int(round(math.sqrt(n * 4 / math.pi))))
            g = (np.stack(np.meshgrid(np.arange(m), np.arange(m), indexing="ij"), -1).reshape(-1, 2) + 0.5
                 + rng.uniform(-0.3, 0.3, (m * m, 2))) / m * side - self.ground_r
            g = g[np.linalg.norm(g, axis=1) <= self.ground_r]
            return self._ground(g)
        if name.startswith("sphere"):
            c, r = self.spheres[int(name[-1])]
            i = np.arange(n) + 0.5
            z = 1 - 2 * i / n
            phi = math.pi * (3 - math.sqrt(5)) * i
            d = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], 1)
            d += rng.normal(0, 0.25 * math.sqrt(4 * math.pi / n), d.shape)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            return c + r * d, d
        m = max(1, int(round(math.sqrt(n / 5))))
        uv = (np.stack(np.meshgrid(np.arange(m), np.arange(m), indexing="ij"), -1).reshape(-1, 2) + 0.5)
        pts, nrm = [], []
        for f in range(5):
            j = (uv + rng.uniform(-0.3, 0.3, uv.shape)) / m * 2 - 1
            p, nn = self._box_face(j, f)
            pts.append(p)
            nrm.append(nn)
        return np.concatenate(pts), np.concatenate(nrm)

    def random(self, name: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points uniform by area, with normals."""
        if name == "ground":
            r = self.ground_r * np.sqrt(rng.uniform(0, 1, n))
            a = rng.uniform(0, 2 * np.pi, n)
            return self._ground(np.stack([r * np.cos(a), r * np.sin(a)], 1))
        if name.startswith("sphere"):
            c, r = self.spheres[int(name[-1])]
            d = rng.normal(size=(n, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            return c + r * d, d
        face = rng.integers(0, 5, n)
        uv = rng.uniform(-1, 1, (n, 2))
        p = np.empty((n, 3))
        nn = np.empty((n, 3))
        for f in range(5):
            k = face == f
            p[k], nn[k] = self._box_face(uv[k], f)
        return p, nn


def procedural_model(n_surfels: int = 20_000, n_gaussians: int = 200_000, *, seed: int = 0,
                     px_size: float | None = None):
    """A model that resembles a trained object scene (:data:`PROCEDURAL_MODEL_DESCRIPTION`).

    px_size: world size of a pixel at the scene centre for the Gaussian scales (default: that of
    :func:`dpges.render.offline.model_orbit`'s 1080p camera around this scene, ~0.0039).
    """
    import torch

    from dpges.kernels.constants import NUM_LAYERS, RIM_WEIGHT
    from dpges.scene.margin import compute_margin
    from dpges.scene.params import GaussianSet, Model, SurfelSet
    from dpges.scene.settings import RenderSettings

    rng = np.random.default_rng(seed)
    shapes = _Shapes()
    areas = shapes.areas()
    total = sum(areas.values())
    h = math.sqrt(total / max(n_surfels, 1))
    if px_size is None:
        # model_orbit: distance = radius / sin(25 deg) * 1.1, f = 540 / tan(25 deg)
        radius = math.sqrt(2 * shapes.ground_r**2 + 0.45**2)
        px_size = radius / math.sin(math.radians(25.0)) * 1.1 * math.tan(math.radians(25.0)) / 540.0

    # surfels: stratified per shape, then trimmed / topped up to exactly n_surfels
    pts, nrm, col = [], [], []
    names = list(areas)
    counts = np.floor(np.array([areas[k] for k in names]) / total * n_surfels).astype(int)
    counts[0] += n_surfels - counts.sum()
    for name, k in zip(names, counts):
        if k <= 0:
            continue
        p, nn = shapes.stratified(name, int(k), rng)
        if len(p) > k:
            keep = rng.choice(len(p), int(k), replace=False)
            p, nn = p[keep], nn[keep]
        elif len(p) < k:
            p2, n2 = shapes.random(name, int(k) - len(p), rng)
            p, nn = np.concatenate([p, p2]), np.concatenate([nn, n2])
        pts.append(p)
        nrm.append(nn)
        col.append(np.tile(shapes.colours[name], (len(p), 1)))
    sp, sn, sc = np.concatenate(pts), np.concatenate(nrm), np.concatenate(col)
    ns = len(sp)
    su = 0.32 * h * rng.uniform(0.9, 1.1, ns)
    sv = su * rng.uniform(0.7, 1.0, ns)
    s_scales = np.stack([su, sv], 1)

    # Gaussians near the same surfaces
    gcounts = rng.multinomial(n_gaussians, np.array([areas[k] for k in names]) / total)
    gp, gn, gc = [], [], []
    for name, k in zip(names, gcounts):
        if k:
            p, nn = shapes.random(name, int(k), rng)
            gp.append(p)
            gn.append(nn)
            gc.append(np.tile(shapes.colours[name], (int(k), 1)))
    gp = np.concatenate(gp) if gp else np.zeros((0, 3))
    gn = np.concatenate(gn) if gn else np.zeros((0, 3))
    gc = np.concatenate(gc) if gc else np.zeros((0, 3))
    ng = len(gp)
    gp = gp + gn * rng.normal(0, 0.25 * h, (ng, 1))
    s1 = px_size * np.exp(rng.uniform(math.log(0.5), math.log(3.0), ng))
    g_scales = np.stack([s1, s1 * rng.uniform(0.3, 1.0, ng), s1 * rng.uniform(0.1, 0.3, ng)], 1)

    def sh0(base: np.ndarray, noise: float) -> np.ndarray:
        from dpges.kernels.colour import rgb_to_sh

        rgb = np.clip(base + rng.normal(0, noise, base.shape), 0.02, 0.98)
        return np.asarray(rgb_to_sh(torch.from_numpy(rgb))).reshape(-1, 1, 3)

    def lobes(n: int) -> np.ndarray:
        sb = np.empty((n, 2, 6))
        sb[..., 0:3] = rng.uniform(-0.4, 0.1, (n, 2, 3))  # softplus_beta -> rho ~ 0.02-0.12
        sb[..., 3] = np.arccos(rng.uniform(-1, 1, (n, 2)))
        sb[..., 4] = rng.uniform(0, 2 * np.pi, (n, 2))
        sb[..., 5] = rng.uniform(-0.5, 1.5, (n, 2))
        return sb

    f32 = dict(dtype=torch.float32)
    surfels = SurfelSet(
        means=torch.tensor(sp, **f32), quats=torch.tensor(_quats(_frames_from_normals(sn, rng)), **f32),
        log_scales=torch.tensor(np.log(s_scales), **f32), sh=torch.tensor(sh0(sc, 0.05), **f32),
        sb=torch.tensor(lobes(ns), **f32))
    surfels.eps = compute_margin(surfels.means, surfels.scales()).to(torch.float32)
    gaussians = GaussianSet(
        means=torch.tensor(gp, **f32), quats=torch.tensor(_quats(_frames_from_normals(gn, rng)) if ng else
                                                           np.zeros((0, 4)), **f32),
        log_scales=torch.tensor(np.log(g_scales), **f32), opacity_raw=torch.tensor(rng.uniform(0.05, 1.0, ng), **f32),
        sh=torch.tensor(sh0(gc, 0.15) if ng else np.zeros((0, 1, 3)), **f32),
        sb=torch.tensor(lobes(ng), **f32), opacity_activation="linear")
    settings = RenderSettings(num_layers=NUM_LAYERS, rim_weight=RIM_WEIGHT, background=(1.0, 1.0, 1.0))
    return Model(gaussians=gaussians, surfels=surfels, settings=settings).validate()
