"""Stage C: joint DP-GES optimisation of surfels and Gaussians (METHOD.md §8.3).

Per iteration: one training view, the differentiable DP-GES render (peel + sort-free splat +
composite, ``dpges.kernels.composite.render_dpges``), the loss

    L = L_rgb + λ1 L_s + λ2 L_scale + λ3 L_t   (+ L_geo when ``cfg.geo``)

and Adam.  With ``cfg.geo``, L_geo = λ_sd L_sd + λ_sn L_sn + λ_sdn L_sdn (``losses.geo_loss``) on
the peel's D_s and N_s against the stage-A maps of the view (``geo_ref``, METHOD.md §15).
Scheduled operations (all from ``cfg``; the paper preset uses the spec's numbers):

| when (iteration i, 1-based)                        | what                                         |
|----------------------------------------------------|----------------------------------------------|
| start, i = eps_recompute_at                        | ε = KNN16-median of 2(s_u + s_v) (§6)         |
| every prune_surfels_every, i ≤ 0.8·total           | prune surfels by max layer-1 coverage / size  |
| every add_every/2, i ≤ 2·add_every (contrib_prune) | GES contribution pruning (score < 0.02)       |
| every add_every, from 3·add_every, until budget, i ≤ 0.8·total | error-driven Gaussian addition  |
| every split_every (if cfg.split), i ≤ 0.8·total    | split Gaussians larger than 2·ε̄              |

Short schedules (the ``cpu`` preset; both are deviations from the paper, whose values the
``paper`` preset keeps): ``lr_scale_c`` multiplies the Gaussian position and opacity learning
rates (the spec's rates are tuned for 25k iterations; at 2.5k a Gaussian can move its linear
opacity by at most ~0.6), and ``surfel_scale_c`` shrinks the stage-A surfels at hand-over (the
w = 30 disc is opaque to 2.6σ where the 2DGS splat it came from was half transparent beyond
~1.1σ).  On lego 200×200 (A 2000 / B 1500 / C 2500 iterations, same stage A/B results): test
PSNR 27.96 (1, 1) -> 28.30 (lr ×5) -> 28.77 (lr ×5, surfels ×0.6); the hand-over render itself
rose 21.9 -> 24.5 dB.  The hand-over still loses ~5 dB against stage A's own 2DGS render (30.0
dB after 3500 iterations), which stage C has to win back: see benchmarks/results/train_lego_cpu.json.
Starting stage B from stage A's splats (``init_b``) raised the hand-over render to 25.5 dB and the
final one (C 5000) from 29.75 to 30.52 dB; a longer stage C (8000) then gave 31.17 dB.

Surfel scales learn at ``lr_surfel_scale_c`` (5e-4, a tenth of the spec's 5e-3): see ``_surfel_scale_lr``.

Coverage threshold: GES uses 4 px (synthetic) / 16 px (real) at its training resolution; we
scale it by the image area relative to 800x800 (so at 200x200 only surfels that are never the
first layer are pruned).  This scaling is our choice (the paper trains at full resolution).
"""

from __future__ import annotations

import math

import torch

from dpges.kernels.composite import GaussianParams, RenderOptions, SurfelParams, render_dpges
from dpges.scene.margin import compute_margin
from dpges.scene.params import GaussianSet, Model, SurfelSet
from dpges.scene.settings import RenderSettings

from .common import ViewSampler, exp_lr, psnr_of
from .config import LR_SURFEL_SCALE_C, TrainConfig
from .convert import to_colour_model
from .densify import (TrainingError, additions_per_call, new_gaussians_at, prune_gaussians_by_score, prune_surfels,
                      sample_error_pixels, split_large_gaussians)
from .losses import geo_loss, l1, rgb_loss, surfel_scale_loss, transmittance_loss
from .optim import ParamStore


def _split_sh(prefix: str, prims, out: dict) -> None:
    out[f"{prefix}.sh_dc"] = prims.sh[:, :1]
    if prims.sh.shape[1] > 1:
        out[f"{prefix}.sh_rest"] = prims.sh[:, 1:]
    if prims.sb is not None:
        out[f"{prefix}.sb"] = prims.sb


class StageC:
    """The joint stage.  Construct with the stage-A surfels and the stage-B (or leftover) Gaussians,
    or with none of them and then ``load_state_dict`` to resume."""

    name = "C"

    def __init__(self, cfg: TrainConfig, data, device: torch.device, surfels: SurfelSet | None = None,
                 gaussians: GaussianSet | None = None, geo_ref: tuple[dict, dict] | None = None):
        self.cfg, self.data, self.device = cfg, data, torch.device(device)
        self.geo_ref = self._check_geo_ref(geo_ref) if cfg.geo else None
        self.total = int(cfg.iters_c)
        self.lr_scale = float(cfg.lr_scale_c if cfg.lr_scale_c is not None else 1.0)
        self.iteration = 0
        self.gen = torch.Generator().manual_seed(cfg.seed * 7919 + 3)
        self.sampler = ViewSampler(len(data.train), seed=cfg.seed * 7919 + 3)
        self.extent = float(data.scene_extent)
        self.background = torch.tensor(data.background, dtype=torch.float32, device=self.device)
        cam0 = data.train[0].camera
        base = 4.0 if data.bounded else 16.0
        self.cover_threshold = base * (cam0.width * cam0.height) / (800.0 * 800.0)
        self.contrib_every = max(1, cfg.add_every // 2)
        self.contrib_until = 2 * cfg.add_every
        self.store: ParamStore | None = None
        if surfels is not None:
            if gaussians is None:
                raise ValueError("StageC needs both surfels and gaussians")
            self._setup(surfels, gaussians)

    # -- set-up ----------------------------------------------------------------------------
    def _check_geo_ref(self, geo_ref) -> tuple[dict, dict]:
        """cfg.geo: the stage-A maps (train view index -> (H,W) depth, (H,W,3) normal), one per view."""
        if geo_ref is None or geo_ref[0] is None or geo_ref[1] is None:
            raise TrainingError("--geo: stage A left no reference depth/normal maps (its result was saved by a run "
                                "without --geo); start a new run with --geo")
        depth, normal = geo_ref
        for view in self.data.train:
            cam = view.camera
            d, n = depth.get(view.index), normal.get(view.index)
            if d is None or n is None or tuple(d.shape) != (cam.height, cam.width) or \
                    tuple(n.shape) != (cam.height, cam.width, 3):
                raise TrainingError(f"--geo: the stage-A reference maps do not match training view {view.index} "
                                    f"({cam.width}x{cam.height}); start a new run with --geo")
        return depth, normal

    def _setup(self, surfels: SurfelSet, gaussians: GaussianSet) -> None:
        cfg = self.cfg
        if len(surfels) == 0:
            raise TrainingError("stage C got no surfels from stage A (no splat reached opacity > 0.8); "
                                "train stage A longer (--iters-a) or check the data")
        surfels = surfels.detach().clone()
        if cfg.surfel_scale_c is not None and cfg.surfel_scale_c != 1.0:
            surfels.log_scales = surfels.log_scales + math.log(cfg.surfel_scale_c)
        surfels = to_colour_model(surfels, cfg.colour, sh_degree=cfg.sh_degree, lobe_rgb=-0.5,
                                  generator=self.gen)
        gaussians = gaussians.detach().clone().switch_to_linear_opacity()
        gaussians = to_colour_model(gaussians, cfg.colour, sh_degree=cfg.sh_degree, lobe_rgb=-0.5,
                                    generator=self.gen)
        eps = compute_margin(surfels.means, surfels.scales(), factor=cfg.eps_factor, smooth=cfg.eps_smooth)
        t = {"s.means": surfels.means, "s.quats": surfels.quats, "s.log_scales": surfels.log_scales, "s.eps": eps,
             "g.means": gaussians.means, "g.quats": gaussians.quats, "g.log_scales": gaussians.log_scales,
             "g.opacity_raw": gaussians.opacity_raw}
        _split_sh("s", surfels, t)
        _split_sh("g", gaussians, t)
        t = {k: v.to(self.device, torch.float32) for k, v in t.items()}
        self.store = ParamStore(t, self._lrs(t))
        self.n_start = len(gaussians) + len(surfels)
        self._reset_stats()

    def _lrs(self, t: dict) -> dict[str, float]:
        ext, k = self.extent, self.lr_scale
        lrs = {"s.means": 1.6e-6 * ext, "g.means": self._g_means_lr(0),
               "s.quats": 1e-3, "g.quats": 1e-3, "s.log_scales": self._surfel_scale_lr(), "g.log_scales": 5e-3,
               "g.opacity_raw": 2.5e-4 * k, "s.sh_dc": 2.5e-3, "g.sh_dc": 2.5e-3,
               "s.sh_rest": 1.25e-4, "g.sh_rest": 1.25e-4, "s.sb": 2.5e-3, "g.sb": 2.5e-3}
        return {k: v for k, v in lrs.items() if k in t}

    def _surfel_scale_lr(self) -> float:
        """Surfel log-scale lr (``cfg.lr_surfel_scale_c``, 5e-4 in every preset; METHOD.md §17.1).

        The scale gradient sees alpha = min(1, w G) only where it is not clamped, and none of the
        discrete effects of a growing disc: its support edge G = 1/255 (where alpha jumps from
        w/255 = 0.12 to 0), the three layer slots it takes from surfels behind it, the Gaussians
        its opaque interior culls.  On lego a finite step along the surfels' own 500-iteration
        change raised the training loss ~300x more than the gradient predicted; at the spec's 5e-3
        a few hundred surfels grew that way and training PSNR fell by 2 dB in the last 20 % of the
        stage, after densification had stopped."""
        lr = self.cfg.lr_surfel_scale_c
        return LR_SURFEL_SCALE_C if lr is None else float(lr)

    def _g_means_lr(self, j: int) -> float:
        """Gaussian position lr at iteration j: 1.6e-5 -> 1.6e-6 (x extent x lr_scale), exponential."""
        k = self.extent * self.lr_scale
        return exp_lr(j, 1.6e-5 * k, 1.6e-6 * k, self.total)

    def _reset_stats(self) -> None:
        ns, ng = self.store["s.means"].shape[0], self.store["g.means"].shape[0]
        self.cover_max = torch.zeros(ns, dtype=torch.long)
        self.score_max = torch.zeros(ng)

    # -- parameters for the renderer -------------------------------------------------------
    def surfel_params(self) -> SurfelParams:
        """The store's surfel leaves through the one activation (``SurfelSet.activated``)."""
        s = self.store.prefix("s")
        return SurfelSet.from_tensors({k: v for k, v in s.items() if k != "eps"}, eps=s["eps"]).activated()

    def gaussian_params(self) -> GaussianParams:
        return GaussianSet.from_tensors(self.store.prefix("g"), opacity_activation="linear").activated()

    def options(self, *, return_score: bool = False, return_maps: bool = False) -> RenderOptions:
        c = self.cfg
        return RenderOptions(num_layers=c.num_layers, w=c.rim_weight, trans_grad=c.trans_grad,
                             return_score=return_score, return_maps=return_maps, backend=c.backend)

    def render(self, camera, *, return_score: bool = False, return_maps: bool = False):
        viewmat = camera.viewmat(self.device)
        K = camera.K_tensor(self.device)
        return render_dpges(self.surfel_params(), self.gaussian_params(), viewmat, K, camera.width, camera.height,
                            self.background, self.options(return_score=return_score, return_maps=return_maps))

    # -- one iteration -----------------------------------------------------------------------
    @torch.no_grad()
    def preview(self, camera) -> torch.Tensor:
        """(H,W,3) render of any camera (a test view) for the hand-over check; changes no state."""
        return self.render(camera).color

    def step(self) -> dict:
        cfg, store = self.cfg, self.store
        j = self.iteration
        store.set_lr("g.means", self._g_means_lr(j))
        view = self.data.train[self.sampler.next()]
        gt = self.data.image(view).to(self.device)
        track = bool(self.cfg.contrib_prune) and j < self.contrib_until
        geo = self.geo_ref is not None
        out = self.render(view.camera, return_score=track, return_maps=geo)
        l_rgb = rgb_loss(out.color, gt, backend=self.cfg.backend)
        l_s = l1(out.peel.color, gt)
        l_scale = surfel_scale_loss(store["s.log_scales"])
        l_t = transmittance_loss(out.peel.trans[..., -1], out.peel.n_layers)
        loss = l_rgb + cfg.lambda_s * l_s + cfg.lambda_scale * l_scale + cfg.lambda_t * l_t
        geo_fields = {}
        if geo:
            cam = view.camera
            l_geo, parts = geo_loss(out.peel.depth, out.peel.normal, out.peel.trans[..., -1],
                                    self.geo_ref[0][view.index].to(self.device),
                                    self.geo_ref[1][view.index].to(self.device), cam.viewmat(self.device),
                                    cam.K_tensor(self.device), (cfg.lambda_sd, cfg.lambda_sn, cfg.lambda_sdn))
            loss = loss + l_geo
            geo_fields = {f"l_{k}": v.item() for k, v in parts.items()}
        if not torch.isfinite(loss):
            raise TrainingError(f"stage C: the loss became {loss.item()} at iteration {j}; "
                                "the last checkpoint is kept — resume with a lower learning rate or report the data")
        loss.backward()
        store.step()
        store.zero_grad()
        with torch.no_grad():
            ids1 = out.peel.ids[..., 0].reshape(-1).long().cpu()
            ids1 = ids1[ids1 >= 0]
            self.cover_max = torch.maximum(self.cover_max,
                                           torch.bincount(ids1, minlength=self.cover_max.shape[0]))
            if track and out.splat.score is not None:
                self.score_max = torch.maximum(self.score_max, out.splat.score.detach().float().cpu())
        self.iteration += 1
        events = self._scheduled(self.iteration)
        fields = {"loss": loss.item(), "l_rgb": l_rgb.item(), "l_s": l_s.item(), "l_t": l_t.item(),
                  "psnr": psnr_of(out.color, gt), "n_surfels": int(store["s.means"].shape[0]),
                  "n_gaussians": int(store["g.means"].shape[0])}
        fields.update(geo_fields)
        fields.update(events)
        return fields

    # -- scheduled operations -----------------------------------------------------------------
    def _scheduled(self, i: int) -> dict:
        cfg, store = self.cfg, self.store
        ev: dict = {}
        changed_s = changed_g = False
        if i == cfg.eps_recompute_at:
            self.recompute_eps()
            ev["eps_recomputed"] = 1
        if cfg.prune_surfels_every and i % cfg.prune_surfels_every == 0 and i <= 0.8 * self.total:
            ev["surfels_pruned"] = prune_surfels(store, self.cover_max, cover_threshold=self.cover_threshold,
                                                 extent=self.extent)
            changed_s = True
        if cfg.contrib_prune and i % self.contrib_every == 0 and i <= self.contrib_until:
            ev["gaussians_pruned"] = prune_gaussians_by_score(store, self.score_max)
            changed_g = True
        # Densification stops at 80% of the stage (as surfel pruning does): primitives added or split
        # at the very end would reach the saved model untrained (added ones are black, opacity 0.5).
        late = i > 0.8 * self.total
        if cfg.add_every and i % cfg.add_every == 0 and i >= 3 * cfg.add_every and not late:
            n_now = store["g.means"].shape[0] + store["s.means"].shape[0]
            n_add = additions_per_call(cfg.budget, n_now, self.n_start)
            if n_add > 0:
                ev["gaussians_added"] = self.add_gaussians(n_add)
                changed_g = True
        if cfg.split and cfg.split_every and i % cfg.split_every == 0 and not late:
            ev["gaussians_split"] = split_large_gaussians(store, store["s.means"], store["s.eps"], generator=self.gen)
            changed_g = True
        if changed_s:
            self.cover_max = torch.zeros(store["s.means"].shape[0], dtype=torch.long)
        if changed_g:
            self.score_max = torch.zeros(store["g.means"].shape[0])
        return {k: v for k, v in ev.items() if v}

    @torch.no_grad()
    def recompute_eps(self) -> None:
        s = self.store
        s.tensors["s.eps"] = compute_margin(s["s.means"], torch.exp(s["s.log_scales"]), factor=self.cfg.eps_factor,
                                            smooth=self.cfg.eps_smooth).contiguous()

    @torch.no_grad()
    def add_gaussians(self, n_add: int) -> int:
        """GES error-driven addition: pixels ∝ squared error, lifted with the current layer-1 depth."""
        views = self.data.train
        per_view = max(1, math.ceil(n_add / len(views)))
        pts = []
        for view in views:
            cam = view.camera
            out = self.render(cam)
            err = ((out.color - self.data.image(view).to(self.device)) ** 2).sum(-1)
            pix = sample_error_pixels(err, per_view, self.gen)
            d1 = out.peel.depths[..., 0].reshape(-1)[pix.to(self.device)]
            ok = torch.isfinite(d1)
            pix, d1 = pix[ok.cpu()], d1[ok]
            if pix.numel() == 0:
                continue
            uv = torch.stack([(pix % cam.width).float() + 0.5, (pix // cam.width).float() + 0.5], -1).to(self.device)
            pts.append(cam.unproject(uv, d1.float()))
        if not pts:
            return 0
        p = torch.cat(pts, 0)[:n_add].float()
        self.store.append("g", new_gaussians_at(p, self.store.prefix("g"), existing=self.store["g.means"].detach(),
                                                generator=self.gen))
        return int(p.shape[0])

    # -- checkpoints / result -----------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "store": self.store.state_dict(), "sampler": self.sampler.state_dict(),
                "gen": self.gen.get_state(), "cover_max": self.cover_max, "score_max": self.score_max,
                "n_start": self.n_start}

    def load_state_dict(self, sd: dict) -> None:
        self.iteration = int(sd["iteration"])
        self.store = ParamStore.from_state_dict(sd["store"], device=self.device)
        self.sampler.load_state_dict(sd["sampler"])
        self.gen.set_state(sd["gen"])
        self.cover_max, self.score_max = sd["cover_max"], sd["score_max"]
        self.n_start = int(sd["n_start"])

    def result(self) -> Model:
        s = {k: v.detach().cpu() for k, v in self.store.prefix("s").items()}
        g = {k: v.detach().cpu() for k, v in self.store.prefix("g").items()}
        surfels = SurfelSet.from_tensors({k: v for k, v in s.items() if k != "eps"}, eps=s["eps"])
        gaussians = GaussianSet.from_tensors(g, opacity_activation="linear")
        return Model(gaussians=gaussians, surfels=surfels, settings=self.render_settings())

    def render_settings(self) -> RenderSettings:
        """What model.ply records so that it renders as trained without its run folder."""
        return RenderSettings(num_layers=self.cfg.num_layers, rim_weight=self.cfg.rim_weight,
                              background=tuple(float(c) for c in self.background.cpu()))
