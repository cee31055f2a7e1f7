"""Stage A: 2DGS from the initial points, giving the surfels (METHOD.md §8.1).

Initialisation (2DGS, facts; code written here): one 2D Gaussian per initial point, isotropic
scale s = sqrt(mean squared distance to the 3 nearest neighbours) (clamped at 1e-7 before the
square root, as 3DGS's ``distCUDA2``), raw quaternion uniform in [0, 1)^4 (2DGS's
``torch.rand``), opacity 0.1 (logit stored), SH DC = (rgb − 0.5)/C0, higher SH = 0.

Each iteration: one training view (ViewSampler), render with :func:`rasterize_2dgs`
(``project_surfels(cutoff=3.0)``, SH colour of the active degree, dataset background), loss

    L = (1 − 0.2) L1 + 0.2 (1 − SSIM)  +  λ_n · mean_x (1 − n_r(x) · α(x) ñ(x))

with λ_n = 0.05 once past ``normal_from`` (2DGS: iteration > 7000), n_r the rendered (blended,
unnormalised) world normal, ñ = V(D) the normal of the rendered depth D (median depth for
bounded scenes, expected depth otherwise; :func:`dpges.kernels.geometry.depth_to_normal`; the loss is
:func:`dpges.kernels.geometry.normal_consistency_from_depth`, compiled),
facing the camera like the rendered normals) and α the detached
rendered alpha (2DGS multiplies the depth normal by it).  Distortion λ = 0 (2DGS default).

Learning rates (Adam, eps 1e-15): xyz 1.6e-4 → 1.6e-6 (× scene extent; log-linear over
``xyz_lr_steps``; 2DGS's delay multiplier 0.01 is inert with its 0 delay steps), SH DC 2.5e-3, SH rest 2.5e-3/20, opacity 0.05,
scaling 5e-3, rotation 1e-3.  The active SH degree is min(cfg.sh_degree, it // sh_interval).

Density control (:mod:`dpges.train.densify_2dgs`): statistics while it < densify_until;
densify + prune when it > densify_from and it % densify_interval == 0 (grad threshold 2e-4 on
the means2d pseudo-gradient, which ``rasterize_2dgs`` gives in 2DGS's NDC units; percent_dense
0.01; prune opacity < 0.05; big-point pruning (> 0.1 extent) once it > reset_interval, no
screen-size pruning (see densify_2dgs); never more than cfg.cap_a splats); opacity reset when it % reset_interval == 0 (and, on a white
background, at it == densify_from), while it < densify_until.

Schedule rule.  ``preset == "paper"`` uses the 2DGS numbers unchanged: densify every 100 from
500, opacity reset every 3000, SH degree +1 every 1000, normal loss after 7000, xyz schedule
over 30000 steps (the 2DGS schedule length; the stage has 20k iterations, METHOD.md §8.1).  Short
presets ("cpu", "tiny") scale every one of these intervals by r = iters_a / 20000 (the paper's
stage length), rounding to the nearest integer and at least 1: e.g. cpu (3000 iterations, r =
0.15) densifies every 15 from 75, resets every 450, raises the SH degree every 150, starts the
normal loss after 1050 and decays xyz over 4500 steps; tiny (120) densifies every iteration.
``densify_until`` is cfg.densify_until_a.
Two guards keep the opacity reset meaningful when intervals shrink (Adam moves a logit by at
most ~lr = 0.05 per step, so recovering from a reset takes a fixed number of iterations, not a
fraction of the stage):

* no densify/prune within ``RESET_GUARD`` = 100 iterations after a reset (2DGS's own gap
  between a reset at 3000 and the next densify at 3100, so paper is unchanged): the splats
  need ~35 steps to climb from 0.01 back over the 0.05 pruning threshold, and pruning 15
  iterations after a reset (cpu) removed every splat;
* no opacity reset within the last ``RESET_RECOVERY`` = 200 iterations of the stage: from 0.01
  the logit needs ~120 steps to pass 0.8, and a reset it cannot recover from would leave no
  surfels (this only bites the tiny preset; paper's last reset is at 12000 of 20000).

Output (:meth:`StageA.result`): the splats with opacity > 0.8 as surfels (position, rotation,
2 scales, SH; eps = 0, stage C computes it), the others as 3D Gaussians (GES-mode leftovers,
scale_3 = 0.1 · mean(s_u, s_v), their sigmoid opacity), and with cfg.geo the reference depth
and normal maps of every training view rendered with the final parameters (METHOD.md §7).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from dpges.data.dataset import SceneData
from dpges.kernels.colour import colour_at
from dpges.kernels.geometry import normal_consistency_from_depth
from dpges.kernels.projection import camera_position, project_surfels
from dpges.kernels.raster2dgs import CUTOFF, NEAR, Raster2DGSOutput, rasterize_2dgs
from dpges.scene.params import GaussianSet, SurfelSet, num_sh_coeffs, rgb_to_sh

from .common import ViewSampler, exp_lr, psnr_of
from .config import TrainConfig
from .densify import TrainingError
from .densify_2dgs import DensifyStats, densify_and_prune, reset_opacity
from .losses import rgb_loss
from .optim import ParamStore

__all__ = ["StageA", "StageAResult", "StageASchedule", "SURFEL_OPACITY"]

PREFIX = "a"
SURFEL_OPACITY = 0.8
"""Splats with opacity above this become surfels (GES's ``surfel_mask``)."""
LEFTOVER_SCALE3 = 0.1
#: third scale (× mean of the two) of a splat saved as a flat 3D Gaussian (mode 2dgs's model)
FLAT_SCALE3 = 1e-3
"""Third scale of a leftover splat turned into a 3D Gaussian: 0.1 · mean(s_u, s_v)."""
RESET_RECOVERY = 200
"""No opacity reset within this many iterations of the stage end (module doc)."""
RESET_GUARD = 100
"""No densify/prune within this many iterations after an opacity reset (module doc)."""
MIN_SURFEL_FRACTION = 0.01
"""Warn when fewer than this fraction of the splats pass the surfel threshold."""

LR_XYZ_INIT, LR_XYZ_FINAL = 1.6e-4, 1.6e-6
LR_SH, LR_OPACITY, LR_SCALING, LR_ROTATION = 2.5e-3, 0.05, 5e-3, 1e-3
LAMBDA_DSSIM, LAMBDA_NORMAL = 0.2, 0.05
GRAD_THRESHOLD, PERCENT_DENSE, MIN_OPACITY = 2e-4, 0.01, 0.05
PAPER_STAGE_LENGTH = 20_000


@dataclass(frozen=True)
class StageASchedule:
    """Iteration numbers of stage A's scheduled operations (module doc, "Schedule rule")."""

    total: int
    densify_from: int
    densify_interval: int
    densify_until: int
    reset_interval: int
    sh_interval: int
    normal_from: int
    xyz_lr_steps: int

    @classmethod
    def from_config(cls, cfg: TrainConfig) -> "StageASchedule":
        total = int(cfg.iters_a)
        base = dict(densify_from=500, densify_interval=100, reset_interval=3000, sh_interval=1000,
                    normal_from=7000, xyz_lr_steps=30_000)
        if cfg.preset != "paper":
            r = total / PAPER_STAGE_LENGTH
            base = {k: max(1, int(round(v * r))) for k, v in base.items()}
        return cls(total=total, densify_until=int(cfg.densify_until_a), **base)

    def densify_at(self, it: int, white_background: bool) -> bool:
        """Densify + prune at ``it``: on the interval, and not within RESET_GUARD iterations after a reset."""
        if not (self.densify_from < it < self.densify_until and it % self.densify_interval == 0):
            return False
        last = self.last_reset_before(it, white_background)
        return last is None or it - last >= RESET_GUARD

    def reset_at(self, it: int, white_background: bool) -> bool:
        if it <= 0 or it >= self.densify_until or it + RESET_RECOVERY > self.total:
            return False
        return it % self.reset_interval == 0 or (white_background and it == self.densify_from)

    def last_reset_before(self, it: int, white_background: bool) -> int | None:
        """The last opacity-reset iteration < ``it`` (None if none); stateless, so resume-safe."""
        m = ((it - 1) // self.reset_interval) * self.reset_interval
        while m > 0 and not self.reset_at(m, white_background):
            m -= self.reset_interval
        cands = [m] if m > 0 else []
        if white_background and self.densify_from < it and self.reset_at(self.densify_from, True):
            cands.append(self.densify_from)
        return max(cands) if cands else None

    def sh_degree_at(self, it: int, max_degree: int) -> int:
        return min(int(max_degree), it // self.sh_interval)


@dataclass
class StageAResult:
    """What stage A hands on."""

    surfels: SurfelSet
    """Splats with opacity > 0.8: position, rotation, 2 log-scales, SH (degree cfg.sh_degree); eps = 0."""
    leftovers: GaussianSet
    """The other splats as 3D Gaussians (sigmoid opacity; log-scale 3 = log(0.1 · mean(s_u, s_v)))."""
    depth_ref: dict[int, Tensor] | None = None
    """cfg.geo only: train view index -> (H,W) CPU depth (median if bounded, else expected; 0 = empty)."""
    normal_ref: dict[int, Tensor] | None = None
    """cfg.geo only: train view index -> (H,W,3) CPU unit world normal of the render (0 = empty)."""
    stats: dict[str, float] = field(default_factory=dict)
    """Counts and fractions for the log."""
    splats: GaussianSet | None = None
    """mode 2dgs only (the model of the 2DGS baseline): every splat, as a GaussianSet with sigmoid
    opacity and a third log-scale of log(1e-3 · mean(s_u, s_v)) (flat; the 2DGS renderer reads
    the first two)."""


def _knn_scales(points: np.ndarray, fallback: float) -> np.ndarray:
    """sqrt(max(mean squared distance to the 3 nearest neighbours, 1e-7)) per point (N,)."""
    n = points.shape[0]
    if n < 2:
        return np.full(n, fallback, dtype=np.float64)
    k = min(4, n)
    d, _ = cKDTree(points.astype(np.float64)).query(points.astype(np.float64), k=k)
    d2 = np.mean(np.asarray(d)[:, 1:] ** 2, axis=1)
    return np.sqrt(np.maximum(d2, 1e-7))


def _clone_tree(obj):
    """Deep copy of nested dicts/lists/tuples with every tensor cloned."""
    if torch.is_tensor(obj):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: _clone_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_clone_tree(v) for v in obj)
    return obj


class StageA:
    """2DGS training of stage A (module doc); the stage protocol of ``dpges.train``."""

    name = "A"

    def __init__(self, cfg: TrainConfig, data: SceneData, device: torch.device | str, **inputs):
        self.cfg = cfg
        self.data = data
        self.device = torch.device(device)
        self.total = int(cfg.iters_a)
        self.iteration = 0
        self.schedule = StageASchedule.from_config(cfg)
        self.extent = float(data.scene_extent)
        self.max_sh = int(cfg.sh_degree)
        self.cap = int(cfg.cap_a)
        self.white = tuple(float(c) for c in data.background) == (1.0, 1.0, 1.0)
        self.background = torch.tensor(data.background, dtype=torch.float32, device=self.device)
        if not data.train:
            raise TrainingError(f"stage A: the dataset {data.root} has no training views")
        self.sampler = ViewSampler(len(data.train), seed=cfg.seed)
        self.generator = torch.Generator().manual_seed(int(cfg.seed))
        self._cams: dict[int, tuple] = {}
        self._result: StageAResult | None = None
        self.store = self._init_store()
        self.stats = DensifyStats.zeros(self.num_splats, self.device)

    # ------------------------------------------------------------------ initialisation
    def _init_store(self) -> ParamStore:
        pts = np.asarray(self.data.points, dtype=np.float32)
        cols = np.asarray(self.data.colors, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise TrainingError(
                f"stage A needs an initial point cloud (N,3); {self.data.root} gave shape {pts.shape}. "
                "For NeRF-Synthetic scenes without points3d.ply pass init_points > 0; for COLMAP scenes "
                "check sparse/0/points3D"
            )
        if cols.shape != pts.shape:
            raise TrainingError(f"stage A: point colours have shape {cols.shape}, positions {pts.shape}")
        if not (np.isfinite(pts).all() and np.isfinite(cols).all()):
            raise TrainingError(f"stage A: the initial points of {self.data.root} contain NaN/inf values")
        n = pts.shape[0]
        if n > self.cap and self.cfg.mode == "2dgs":
            # the 2DGS baseline's budget is its model size: start from a random subset, as stage B does
            keep = torch.randperm(n, generator=self.generator)[: self.cap].sort().values.numpy()
            pts, cols, n = pts[keep], cols[keep], self.cap
        if n > self.cap:
            warnings.warn(f"stage A starts from {n} points, more than cap_a = {self.cap}; "
                          "densification will only prune", RuntimeWarning, stacklevel=3)
        scale = _knn_scales(pts, 0.01 * self.extent)
        dev = self.device
        log_s = torch.from_numpy(np.log(scale)).float()[:, None].repeat(1, 2)
        quats = torch.rand((n, 4), generator=self.generator, dtype=torch.float32)
        # A (measure-zero) all-zero draw would have no rotation.
        quats[quats.norm(dim=1) == 0, 0] = 1.0
        rgb = torch.from_numpy(cols).float()
        params = {
            "means": torch.from_numpy(pts).float(),
            "quats": quats,
            "log_scales": log_s,
            "opacity_raw": torch.full((n,), math.log(0.1 / 0.9)),
            "sh_dc": rgb_to_sh(rgb)[:, None, :],
            "sh_rest": torch.zeros(n, num_sh_coeffs(self.max_sh) - 1, 3),
        }
        params = {f"{PREFIX}.{k}": v.to(dev) for k, v in params.items()}
        return ParamStore(params, self._lrs(0))

    def _lrs(self, it: int) -> dict[str, float]:
        return {
            f"{PREFIX}.means": self._xyz_lr(it),
            f"{PREFIX}.quats": LR_ROTATION,
            f"{PREFIX}.log_scales": LR_SCALING,
            f"{PREFIX}.opacity_raw": LR_OPACITY,
            f"{PREFIX}.sh_dc": LR_SH,
            f"{PREFIX}.sh_rest": LR_SH / 20.0,
        }

    def _xyz_lr(self, it: int) -> float:
        return exp_lr(it, LR_XYZ_INIT * self.extent, LR_XYZ_FINAL * self.extent, self.schedule.xyz_lr_steps)

    # ------------------------------------------------------------------ rendering
    @property
    def num_splats(self) -> int:
        return int(self.store[f"{PREFIX}.means"].shape[0])

    def _camera(self, idx: int):
        c = self._cams.get(idx)
        if c is None:
            cam = self.data.train[idx].camera
            V = cam.viewmat(self.device, torch.float32)
            K = cam.K_tensor(self.device, torch.float32)
            c = (V, K, camera_position(V), int(cam.width), int(cam.height))
            self._cams[idx] = c
        return c

    def render(self, idx: int, sh_degree: int | None = None, sink: Tensor | None = None):
        """Render training view ``idx`` (default SH degree: the one active now); returns
        (Raster2DGSOutput, SurfelProjection)."""
        V, K, campos, w, h = self._camera(idx)
        f = self.store.prefix(PREFIX)
        deg = self.schedule.sh_degree_at(self.iteration, self.max_sh) if sh_degree is None else sh_degree
        proj = project_surfels(f["means"], f["quats"], torch.exp(f["log_scales"]), V, K, w, h, near=NEAR,
                               cutoff=CUTOFF, backend=self.cfg.backend)
        colours = colour_at(f["means"], campos, f["sh_dc"], f["sh_rest"], deg, backend=self.cfg.backend)
        out = rasterize_2dgs(proj.transmats, colours, torch.sigmoid(f["opacity_raw"]), proj.depths, proj.means2d,
                             proj.radii, proj.normals, proj.valid, w, h, background=self.background,
                             means2d_grad_sink=sink, backend=self.cfg.backend)
        return out, proj

    @torch.no_grad()
    def preview(self, camera) -> Tensor:
        """(H,W,3) render of any camera (a test view) at the active SH degree, for the hand-over
        check of ``dpges.train.pipeline``; changes no state."""
        V = camera.viewmat(self.device, torch.float32)
        K = camera.K_tensor(self.device, torch.float32)
        f = self.store.prefix(PREFIX)
        deg = self.schedule.sh_degree_at(self.iteration, self.max_sh)
        proj = project_surfels(f["means"], f["quats"], torch.exp(f["log_scales"]), V, K, camera.width, camera.height,
                               near=NEAR, cutoff=CUTOFF, backend=self.cfg.backend)
        colours = colour_at(f["means"], camera_position(V), f["sh_dc"], f["sh_rest"], deg, backend=self.cfg.backend)
        return rasterize_2dgs(proj.transmats, colours, torch.sigmoid(f["opacity_raw"]), proj.depths, proj.means2d,
                              proj.radii, proj.normals, proj.valid, camera.width, camera.height,
                              background=self.background, backend=self.cfg.backend).color

    def _surface_depth(self, out: Raster2DGSOutput) -> Tensor:
        return out.depth_median if self.data.bounded else out.depth_expected

    # ------------------------------------------------------------------ protocol
    def step(self) -> dict[str, float | int]:
        it = self.iteration + 1
        sch = self.schedule
        self.store.set_lr(f"{PREFIX}.means", self._xyz_lr(it))
        deg = sch.sh_degree_at(it, self.max_sh)
        idx = self.sampler.next()
        view = self.data.train[idx]
        gt = self.data.image(view).to(self.device)
        V, K, _, w, h = self._camera(idx)
        n = self.num_splats
        sink = torch.zeros(n, 2, device=self.device, requires_grad=True)
        out, proj = self.render(idx, deg, sink)
        loss_rgb = rgb_loss(out.color, gt, LAMBDA_DSSIM, backend=self.cfg.backend)
        loss = loss_rgb
        l_normal = 0.0
        if it > sch.normal_from:
            ln = normal_consistency_from_depth(out.normal, self._surface_depth(out), out.alpha.detach(), V, K,
                                               backend=self.cfg.backend)
            loss = loss + LAMBDA_NORMAL * ln
            l_normal = float(ln.detach())
        if not bool(torch.isfinite(loss.detach())):
            raise TrainingError(
                f"stage A iteration {it}: the loss is {float(loss.detach())} (view {view.name}, {n} splats); "
                "lower the learning rates or check the input images for NaN values"
            )
        loss.backward()

        info: dict[str, float | int] = {"loss": float(loss.detach()), "psnr": psnr_of(out.color, gt),
                                        "l_normal": l_normal, "sh_degree": deg}
        if it < sch.densify_until:
            self.stats.add(sink.grad, proj.valid, proj.radii)
        if sch.densify_at(it, self.white):
            self.stats, counts = densify_and_prune(
                self.store, self.stats, prefix=PREFIX, grad_threshold=GRAD_THRESHOLD, percent_dense=PERCENT_DENSE,
                extent=self.extent, min_opacity=MIN_OPACITY, prune_big=it > sch.reset_interval,
                max_screen_size=None, cap=self.cap, generator=self.generator)
            counts.pop("n")
            info.update(counts)
        if sch.reset_at(it, self.white):
            reset_opacity(self.store, PREFIX)
            info["opacity_reset"] = 1
        self.store.step()
        self.store.zero_grad()
        self.iteration = it
        self._result = None
        n_surf = int((torch.sigmoid(self.store[f"{PREFIX}.opacity_raw"].detach()) > SURFEL_OPACITY).sum())
        info.update(n_splats=self.num_splats, n_surfels=n_surf, n_gaussians=self.num_splats - n_surf)
        return info

    def state_dict(self) -> dict:
        """A snapshot (tensors copied: ParamStore.state_dict's CPU tensors alias the live ones)."""
        return _clone_tree({
            "name": self.name,
            "iteration": self.iteration,
            "store": self.store.state_dict(),
            "stats": self.stats.state_dict(),
            "sampler": self.sampler.state_dict(),
            "generator": self.generator.get_state(),
        })

    def load_state_dict(self, sd: dict) -> None:
        if sd.get("name") != self.name:
            raise TrainingError(f"stage A cannot load a checkpoint of stage {sd.get('name')!r}")
        sd = _clone_tree(sd)  # training must not write into the caller's dict
        store = ParamStore.from_state_dict(sd["store"], self.device, eps=1e-15)
        stats = DensifyStats.from_state_dict(sd["stats"], self.device)
        if len(stats) != int(store[f"{PREFIX}.means"].shape[0]):
            raise TrainingError("stage A checkpoint is inconsistent: statistics and splats differ in size")
        self.store, self.stats = store, stats
        self.sampler.load_state_dict(sd["sampler"])
        self.generator.set_state(sd["generator"])
        self.iteration = int(sd["iteration"])
        self._result = None

    # ------------------------------------------------------------------ output
    @torch.no_grad()
    def result(self) -> StageAResult:
        """Split the splats at opacity 0.8 into surfels and leftover 3D Gaussians (module doc).

        Raises:
            TrainingError: no splat is opaque enough to become a surfel.
        """
        if self._result is not None:
            return self._result
        f = {k: v.detach().clone() for k, v in self.store.prefix(PREFIX).items()}
        opac = torch.sigmoid(f["opacity_raw"])
        is_surf = opac > SURFEL_OPACITY
        n, n_s = int(opac.shape[0]), int(is_surf.sum())
        baseline = self.cfg.mode == "2dgs"  # its model is every splat: no surfel is needed
        if n_s == 0 and not baseline:
            raise TrainingError(
                f"stage A produced no surfel: none of the {n} splats reached opacity > {SURFEL_OPACITY} after "
                f"{self.iteration} iterations (max {float(opac.max()) if n else 0.0:.3f}); train stage A longer "
                "(--iters-a) or check the images/cameras"
            )
        if n_s < MIN_SURFEL_FRACTION * n and not baseline:
            warnings.warn(f"stage A: only {n_s} of {n} splats ({100.0 * n_s / n:.2f}%) have opacity > "
                          f"{SURFEL_OPACITY} and become surfels; stage A may be too short", RuntimeWarning,
                          stacklevel=2)
        sh = torch.cat([f["sh_dc"], f["sh_rest"]], 1)
        surfels = SurfelSet(means=f["means"][is_surf], quats=f["quats"][is_surf], log_scales=f["log_scales"][is_surf],
                            sh=sh[is_surf], eps=torch.zeros(n_s, dtype=f["means"].dtype, device=f["means"].device))
        rest = ~is_surf
        ls = f["log_scales"][rest]
        s3 = torch.log(LEFTOVER_SCALE3 * torch.exp(ls).mean(dim=1, keepdim=True))
        leftovers = GaussianSet(means=f["means"][rest], quats=f["quats"][rest], log_scales=torch.cat([ls, s3], 1),
                                opacity_raw=f["opacity_raw"][rest], sh=sh[rest], opacity_activation="sigmoid")
        splats = None
        if self.cfg.mode == "2dgs":
            ls = f["log_scales"]
            flat = torch.log(FLAT_SCALE3 * torch.exp(ls).mean(dim=1, keepdim=True))
            splats = GaussianSet(means=f["means"], quats=f["quats"], log_scales=torch.cat([ls, flat], 1),
                                 opacity_raw=f["opacity_raw"], sh=sh, opacity_activation="sigmoid")
        res = StageAResult(surfels=surfels, leftovers=leftovers, splats=splats,
                           stats={"n_splats": n, "n_surfels": n_s, "n_leftovers": n - n_s,
                                  "surfel_fraction": n_s / max(n, 1)})
        if self.cfg.geo:
            res.depth_ref, res.normal_ref = {}, {}
            for i, view in enumerate(self.data.train):
                out, _ = self.render(i)
                nrm = out.normal
                norm = nrm.norm(dim=-1, keepdim=True)
                unit = torch.where(norm > 0, nrm / norm.clamp_min(1e-12), torch.zeros_like(nrm))
                res.depth_ref[view.index] = self._surface_depth(out).detach().cpu()
                res.normal_ref[view.index] = unit.detach().cpu()
        self._result = res
        return res
