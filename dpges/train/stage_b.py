"""Stage B: Gaussian initialisation with DBS-MCMC, its Beta kernel replaced by a Gaussian (METHOD.md §8.2).

Initialisation (from ``data.points`` / ``data.colors``, or with ``cfg.init_b = "splats"`` from
stage A's splat centres and DC colours (:func:`splat_points`); at most ``cap_B`` of them,
subsampled with the stage generator when there are more):

* isotropic log-scale log sqrt(mean of the squared distances to the 3 nearest neighbours)
  (3DGS/3DGS-MCMC ``distCUDA2``; floor 1e-7 on the mean square), identity rotation,
  opacity 0.5 (raw logit 0, the 3DGS-MCMC initial value);
* colour ``cfg.colour``: ``"sb"`` = SH degree 0 DC from the point colour + 2 spherical-beta lobes
  as DBS initialises them (raw rgb 0, θ ~ U[0, π], φ ~ U[0, 2π], b̃ = 0); ``"sh"`` = DC from the
  colour, higher degrees zero, the active degree rising every ``sh_every`` iterations.

Per iteration: one training view; projection with :func:`project_gaussians` (EWA, cutoff 3.4,
with the 0.1 px² Mip filter of the DP-GES joint stage — DBS/gsplat use none, but stage C renders
the same Gaussians with it, so training them with it here makes the hand-over seamless);
colour per Gaussian; sorted front-to-back compositing with :func:`rasterize_3dgs`
(α = min(0.99, σ G)); the loss

    L = 0.8 L1 + 0.2 (1 − SSIM)  +  0.01 mean σ + 0.01 mean s     (the last two while densifying)

(σ sigmoid opacity, s activated scales; both positive, so |·| is the identity); Adam; then the
MCMC position noise Δx = Σ z (1 − σ)^100 · 5e4 · lr_xyz (:mod:`dpges.train.mcmc`).

Learning rates: xyz 1.6e-4 → 1.6e-6 (× scene extent, exponential over the stage), SH DC
2.5e-3, SH rest 2.5e-3/20, SB 2.5e-3, opacity 0.05, scaling 5e-3, rotation 1e-3.

Schedule (i = iteration count after the step, 1-based).  DBS-MCMC relocates and grows every 100
iterations in (500, 25 000) of a 30k run; the spec trains stage B for 20k, so with the paper
preset the window covers the whole stage.  Short presets scale the window with
f = min(1, total / 20 000):

    start = round(500 f),   every = max(10, round(100 f)),   until = round(25 000 f),
    sh_every = max(1, round(1000 f))

(``every`` keeps a floor of 10 iterations so that relocated Gaussians get some optimisation
before they are judged again).  At each scheduled i with start < i < until: relocate the dead
Gaussians (σ ≤ 0.005) onto live ones drawn ∝ σ, then grow by 5 % up to
cap_B = 0.5 · cfg.budget (METHOD.md §12-A15); the ``3dgs`` baseline mode, whose model this stage
is, grows up to the whole budget.

``result()`` is a :class:`GaussianSet` with sigmoid opacity (stage C switches it to linear).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from dpges.kernels.colour import colour_at, sh_to_rgb
from dpges.kernels.composite import GaussianParams
from dpges.kernels.projection import camera_position, project_gaussians
from dpges.kernels.raster3dgs import rasterize_3dgs
from dpges.scene.params import GaussianSet, num_sh_coeffs, rgb_to_sh

from .common import ViewSampler, exp_lr, psnr_of
from .config import TrainConfig
from .convert import sb_lobes_init
from .densify import TrainingError
from .losses import rgb_loss
from .mcmc import MIN_OPACITY, grow, position_noise, relocate_dead
from .optim import ParamStore

#: 2D Mip filter variance (px²) of the projection; the DP-GES joint stage uses the same.
MIP = 0.1
#: spherical-beta lobes per Gaussian (DBS ``sb_number``).
SB_LOBES = 2
#: DBS / 3DGS-MCMC constants.
NOISE_LR = 5e4
OPACITY_REG = 0.01
SCALE_REG = 0.01
GROWTH_RATE = 0.05
#: the spec's stage-B length, the reference of the schedule scaling.
REFERENCE_ITERS = 20_000


def mcmc_schedule(total: int) -> dict[str, int]:
    """The scaled DBS-MCMC intervals for a stage of ``total`` iterations (module doc)."""
    f = min(1.0, max(int(total), 1) / REFERENCE_ITERS)
    return {"start": int(round(500 * f)), "every": max(10, int(round(100 * f))),
            "until": int(round(25_000 * f)), "sh_every": max(1, int(round(1000 * f)))}


def init_log_scales(points: np.ndarray) -> np.ndarray:
    """(N,) log sqrt(mean squared distance to the 3 nearest other points); floor 1e-7 on the mean.

    Fewer than 4 points use the neighbours there are; a single point gets scale 0.1."""
    n = points.shape[0]
    if n < 2:
        return np.full(n, 0.5 * math.log(1e-2), dtype=np.float64)
    k = min(4, n)
    d, _ = cKDTree(points.astype(np.float64)).query(points.astype(np.float64), k=k)
    d2 = np.mean(np.asarray(d)[:, 1:] ** 2, axis=1)
    return 0.5 * np.log(np.maximum(d2, 1e-7))


def splat_points(stage_a_result) -> tuple[np.ndarray, np.ndarray]:
    """Stage A's splats (surfels and leftovers) as an initial point cloud for stage B.

    Returns ``(points, colours)``: (N, 3) centres and (N, 3) view-independent colours
    clip(0.5 + C0 · DC, 0, 1), surfels first.  A deviation from the paper (which starts stage B
    from the dataset's points) for short schedules: on NeRF-Synthetic those are random points
    in a box, which 1.5k MCMC iterations leave as fog (median opacity 0.06 on lego)."""
    parts = [stage_a_result.surfels, stage_a_result.leftovers]
    pts = torch.cat([p.means.detach().float().cpu() for p in parts])
    cols = torch.cat([sh_to_rgb(p.sh[:, 0].detach().float().cpu()) for p in parts]).clamp(0.0, 1.0)
    return pts.numpy(), cols.numpy()


class StageB:
    """Gaussian-kernel MCMC training of 3D Gaussians (see the module doc).

    Args:
        cfg: resolved :class:`TrainConfig` (uses iters_b, budget, colour, sh_degree, seed, backend).
        data: :class:`SceneData` (train views, points, colours, background, extent).
        device: torch device of the parameters.
        points: optional ``(points, colours)`` to start from instead of ``data.points`` /
            ``data.colors`` (:func:`splat_points`).
    """

    name = "B"

    def __init__(self, cfg: TrainConfig, data, device: torch.device,
                 points: tuple[np.ndarray, np.ndarray] | None = None):
        self.cfg, self.data, self.device = cfg, data, torch.device(device)
        self.total = int(cfg.iters_b)
        self.iteration = 0
        self.gen = torch.Generator().manual_seed(cfg.seed * 7919 + 2)
        self.sampler = ViewSampler(len(data.train), seed=cfg.seed * 7919 + 2)
        self.extent = float(data.scene_extent)
        self.background = torch.tensor(data.background, dtype=torch.float32, device=self.device)
        # the full model leaves half the budget to the surfels (A15); the 3dgs baseline has it all
        self.cap = max(1, int((1.0 if cfg.mode == "3dgs" else 0.5) * int(cfg.budget)))
        self.colour = cfg.colour
        if self.colour not in ("sb", "sh"):
            raise ValueError(f"stage B: unknown colour model {self.colour!r} (expected 'sb' or 'sh')")
        self.max_sh = 0 if self.colour == "sb" else int(cfg.sh_degree)
        self.sched = mcmc_schedule(self.total)
        t = self._initial_tensors(points)
        self.store = ParamStore(t, self._lrs(t))

    # -- set-up ----------------------------------------------------------------------------
    def _initial_tensors(self, points: tuple[np.ndarray, np.ndarray] | None) -> dict[str, torch.Tensor]:
        pts, cols = points if points is not None else (self.data.points, self.data.colors)
        pts = np.asarray(pts, dtype=np.float32).reshape(-1, 3)
        cols = np.asarray(cols, dtype=np.float32).reshape(-1, 3)
        if pts.shape[0] == 0:
            raise TrainingError(f"stage B: the scene {self.data.root} has no initial points; "
                                "give a points3d.ply / sparse model or use random points (--init-points)")
        if cols.shape[0] != pts.shape[0]:
            raise TrainingError(f"stage B: {pts.shape[0]} initial points but {cols.shape[0]} colours")
        if not (np.isfinite(pts).all() and np.isfinite(cols).all()):
            raise TrainingError(f"stage B: the initial point cloud of {self.data.root} has NaN/inf values")
        if pts.shape[0] > self.cap:
            keep = torch.randperm(pts.shape[0], generator=self.gen)[: self.cap].numpy()
            keep.sort()
            pts, cols = pts[keep], cols[keep]
        n = pts.shape[0]
        quats = torch.zeros((n, 4))
        quats[:, 0] = 1.0
        t = {
            "g.means": torch.from_numpy(pts),
            "g.quats": quats,
            "g.log_scales": torch.from_numpy(init_log_scales(pts)).float()[:, None].repeat(1, 3),
            "g.opacity_raw": torch.zeros(n),  # logit(0.5)
            "g.sh_dc": rgb_to_sh(torch.from_numpy(np.clip(cols, 0.0, 1.0)))[:, None, :],
        }
        rest = num_sh_coeffs(self.max_sh) - 1
        if rest > 0:
            t["g.sh_rest"] = torch.zeros((n, rest, 3))
        if self.colour == "sb":
            t["g.sb"] = sb_lobes_init(n, SB_LOBES, 0.0, generator=self.gen)
        return {k: v.to(self.device, torch.float32).contiguous() for k, v in t.items()}

    def _lrs(self, t: dict) -> dict[str, float]:
        lrs = {"g.means": 1.6e-4 * self.extent, "g.quats": 1e-3, "g.log_scales": 5e-3, "g.opacity_raw": 0.05,
               "g.sh_dc": 2.5e-3, "g.sh_rest": 2.5e-3 / 20.0, "g.sb": 2.5e-3}
        return {k: v for k, v in lrs.items() if k in t}

    def lr_xyz(self, j: int) -> float:
        return exp_lr(j, 1.6e-4 * self.extent, 1.6e-6 * self.extent, self.total)

    def sh_degree(self, j: int) -> int:
        """Active SH degree at (0-based) iteration j."""
        return min(self.max_sh, j // self.sched["sh_every"])

    def densifying(self, i: int) -> bool:
        """Whether the regularisers are on at 1-based iteration i (the MCMC window)."""
        return i < self.sched["until"]

    # -- rendering -------------------------------------------------------------------------
    def _colours(self, g: GaussianParams, campos: torch.Tensor, degree: int) -> torch.Tensor:
        if self.colour == "sb":
            return colour_at(g.means, campos, g.sh, None, 0, sb=g.sb, backend=self.cfg.backend)
        return colour_at(g.means, campos, g.sh, None, degree, backend=self.cfg.backend)

    def render(self, camera, *, degree: int | None = None):
        """Render the current Gaussians into ``camera``.

        Returns ``(out, opacities, scales)``: the :class:`Raster3DGSOutput` (``out.color`` (H,W,3))
        and the activated (N,) opacities and (N,3) scales used (for the regularisers).
        """
        if degree is None:
            degree = self.sh_degree(self.iteration)
        viewmat = camera.viewmat(self.device)
        K = camera.K_tensor(self.device)
        # the store's leaves through the one activation (sigmoid opacity in this stage)
        g = GaussianSet.from_tensors(self.store.prefix("g"), opacity_activation="sigmoid").activated()
        op, scales = g.opacities, g.scales
        proj = project_gaussians(g.means, g.quats, scales, op, viewmat, K, camera.width, camera.height,
                                 mip=MIP, backend=self.cfg.backend)
        colours = self._colours(g, camera_position(viewmat), degree)
        out = rasterize_3dgs(proj.means2d, proj.conics, proj.opacities, colours, proj.depths, proj.radii, proj.valid,
                             camera.width, camera.height, background=self.background, backend=self.cfg.backend)
        return out, op, scales

    @torch.no_grad()
    def preview(self, camera) -> torch.Tensor:
        """(H,W,3) render of any camera (a test view) for the hand-over check; changes no state."""
        return self.render(camera)[0].color

    # -- one iteration -----------------------------------------------------------------------
    def step(self) -> dict:
        store = self.store
        j = self.iteration
        lr = self.lr_xyz(j)
        store.set_lr("g.means", lr)
        view = self.data.train[self.sampler.next()]
        gt = self.data.image(view).to(self.device)
        out, op, scales = self.render(view.camera, degree=self.sh_degree(j))
        l_rgb = rgb_loss(out.color, gt, backend=self.cfg.backend)
        loss = l_rgb
        if self.densifying(j + 1):
            loss = loss + OPACITY_REG * op.mean() + SCALE_REG * scales.mean()
        if not torch.isfinite(loss):
            raise TrainingError(f"stage B: the loss became {loss.item()} at iteration {j}; "
                                "the last checkpoint is kept — resume with a lower learning rate or report the data")
        loss.backward()
        store.step()
        store.zero_grad()
        with torch.no_grad():
            g = store.prefix("g")
            g["means"].add_(position_noise(g["means"], g["quats"], g["log_scales"], torch.sigmoid(g["opacity_raw"]),
                                           lr, noise_lr=NOISE_LR, generator=self.gen))
        self.iteration += 1
        fields = {"loss": float(loss.detach()), "l_rgb": float(l_rgb.detach()), "psnr": psnr_of(out.color, gt)}
        fields.update(self._scheduled(self.iteration))
        fields["n_gaussians"] = int(store["g.means"].shape[0])
        return fields

    def _scheduled(self, i: int) -> dict:
        sc = self.sched
        if not (sc["start"] < i < sc["until"] and i % sc["every"] == 0):
            return {}
        ev = {"relocated": relocate_dead(self.store, "g", min_opacity=MIN_OPACITY, generator=self.gen),
              "added": grow(self.store, self.cap, "g", rate=GROWTH_RATE, min_opacity=MIN_OPACITY,
                            generator=self.gen)}
        return {k: v for k, v in ev.items() if v}

    # -- checkpoints / result -----------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything to continue bit-for-bit.  The store's tensors are *not* copied (on the CPU
        they alias the live parameters): save it (``save_checkpoint``) before stepping on."""
        return {"iteration": self.iteration, "store": self.store.state_dict(), "sampler": self.sampler.state_dict(),
                "gen": self.gen.get_state(), "cap": self.cap, "colour": self.colour}

    def load_state_dict(self, sd: dict) -> None:
        if sd.get("colour", self.colour) != self.colour:
            raise TrainingError(f"stage B checkpoint uses colour {sd['colour']!r} but the config says {self.colour!r}")
        self.iteration = int(sd["iteration"])
        self.store = ParamStore.from_state_dict(sd["store"], device=self.device)
        self.sampler.load_state_dict(sd["sampler"])
        self.gen.set_state(sd["gen"])
        self.cap = int(sd.get("cap", self.cap))

    def result(self) -> GaussianSet:
        g = {k: v.detach().cpu().clone() for k, v in self.store.prefix("g").items()}
        return GaussianSet.from_tensors(g, opacity_activation="sigmoid")
