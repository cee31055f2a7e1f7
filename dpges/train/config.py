"""The training configuration: one flat dataclass, presets, and variant switches (METHOD.md §8).

Fields left at ``None`` are filled from the preset (``resolve``); the resolved config is what a
run saves to ``OUT/config.json`` and what ``--resume`` checks against.

Presets:

* ``paper`` — the paper's schedule for a GPU: stage A 20k, stage B 20k, stage C 25k
  iterations, primitive budget per dataset (METHOD.md §8.2 table; 150k for NeRF-Synthetic).
* ``cpu``   — the same pipeline scaled to 2 CPU cores (fewer iterations, smaller budget).

Modes (the paper's variants, METHOD.md §8.4):

* ``full`` — DP-GES Full: SB colour, MCMC Gaussians (stage B), splitting, KNN ε.
* ``base`` — DP-GES Base: SH colour, GES densification (Gaussians = leftover 2DGS splats).
* ``ges``  — the GES baseline the method is compared against: w = 255, 1 layer, no
  transmittance gradient, SH colour, GES densification.
* ``3dgs`` — the sorted-splatting baseline at the same budget (3DGS-MCMC / DBS style): stage B
  alone, 3D Gaussians only, SH colour, MCMC relocation and growth up to the whole budget, from
  the dataset's points, for the full model's total iteration count (A + B + C).
* ``2dgs`` — the 2DGS baseline: stage A alone, grown up to the whole budget, for the same total
  iteration count; the model is every 2D splat, rendered by the sorted 2DGS rasterizer.

``--help`` shows the per-preset and per-mode default of every option left at ``None`` here
(:meth:`TrainConfig.default_text`); ``dpges train ... --print-config`` prints the resolved values.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

from dpges.configs import OptionError, option_name, validate_config

#: stage-C surfel log-scale learning rate of every preset (a tenth of the spec's 5e-3; METHOD.md §17.1)
LR_SURFEL_SCALE_C = 5e-4

PRESETS: dict[str, dict] = {
    "paper": dict(iters_a=20_000, iters_b=20_000, iters_c=25_000, budget=150_000, checkpoint_every=2_000,
                  init_points=100_000, cap_a=1_000_000,
                  densify_until_a=15_000, eps_recompute_at=4_000, split_every=2_000, add_every=1_000,
                  prune_surfels_every=1_000, sh_degree=3, lr_scale_c=1.0, surfel_scale_c=1.0, init_b="points",
                  lr_surfel_scale_c=LR_SURFEL_SCALE_C),
    # cpu: measured on lego 200x200 (stage C of benchmarks/train_lego.py): stage A is cheap and
    # decides the surfels (2000 -> 3500 iterations: 2DGS test PSNR 28.7 -> 30.0 dB), stage C keeps
    # improving past 2500 (28.7 -> 29.1 dB at 4000), stage B costs most per iteration.  Stage B
    # from stage A's splats instead of the random points (init_b): B 624 -> 333 s, its sorted test
    # render 27.2 -> 30.9 dB, the full model 29.75 -> 30.52 dB (A 4000 / B 1500 / C 5000), and
    # 31.17 dB with C 8000 (the time the cheaper stage B saved; ~35 min at 1 thread beside a 2nd run).
    "cpu": dict(iters_a=4_000, iters_b=1_500, iters_c=8_000, budget=50_000, checkpoint_every=500,
                init_points=20_000, cap_a=25_000,
                densify_until_a=3_000, eps_recompute_at=1_000, split_every=1_000, add_every=500,
                prune_surfels_every=500, sh_degree=3, lr_scale_c=5.0, surfel_scale_c=0.6, init_b="splats",
                lr_surfel_scale_c=LR_SURFEL_SCALE_C),
    "tiny": dict(iters_a=400, iters_b=120, iters_c=150, budget=4_000, checkpoint_every=60,
                 init_points=2_000, cap_a=3_000,
                 densify_until_a=90, eps_recompute_at=40, split_every=50, add_every=30,
                 prune_surfels_every=40, sh_degree=1, lr_scale_c=5.0, surfel_scale_c=0.6, init_b="splats",
                 lr_surfel_scale_c=LR_SURFEL_SCALE_C),
}

MODES: dict[str, dict] = {
    # contrib_prune off for MCMC Gaussians: METHOD.md §12-A13 ("disable it if the MCMC-initialised set
    # loses quality") — on lego it removed 71% of them in its first call
    "full": dict(colour="sb", gaussian_init="mcmc", num_layers=3, rim_weight=30.0, trans_grad=True, split=True,
                 eps_smooth=True, contrib_prune=False),
    "base": dict(colour="sh", gaussian_init="ges", num_layers=3, rim_weight=30.0, trans_grad=True, split=True,
                 eps_smooth=True, contrib_prune=True),
    # lambda_scale 0: L_scale is a DP-GES loss, not GES's; with w = 255 the clamp gate passes no
    # geometry gradient, so Adam turned the lone 1e-5 L_scale gradient into full-rate shrinking and
    # the size/coverage prune removed every surfel (7770 -> 1 on lego, 5000 stage-C iterations)
    "ges": dict(colour="sh", gaussian_init="ges", num_layers=1, rim_weight=255.0, trans_grad=False, split=False,
                eps_smooth=False, contrib_prune=True, lambda_scale=0.0),
    # the baselines: one stage each (``stages``); the DP-GES switches do not apply to them
    "3dgs": dict(colour="sh", init_b="points"),
    "2dgs": dict(colour="sh"),
}

#: the stages each mode trains (a stage's result is handed to the next)
STAGES: dict[str, tuple[str, ...]] = {"full": ("A", "B", "C"), "base": ("A", "C"), "ges": ("A", "C"),
                                      "3dgs": ("B",), "2dgs": ("A",)}

#: what the baselines' one stage trains for: the full model's total iteration count
BASELINE_STAGE = {"3dgs": "b", "2dgs": "a"}


@dataclass
class TrainConfig:
    """Train DP-GES on a dataset folder (NeRF-Synthetic or COLMAP layout, auto-detected):
    stage A (2DGS -> surfels), stage B (Gaussian-kernel MCMC -> Gaussians), stage C (joint
    DP-GES with depth peeling).  Writes OUT/config.json, checkpoints, model.ply and a JSON-lines
    log; --resume continues an interrupted run."""

    data: Path = field(metadata={"exists": True})
    """Dataset folder (NeRF-Synthetic transforms_*.json, or COLMAP images/ + sparse/0)."""
    out: Path
    """Output folder of the run."""
    preset: Literal["cpu", "paper", "tiny"] = "cpu"
    """Iteration counts and budgets: cpu (2 CPU cores), paper (the paper's, for a GPU), tiny (tests)."""
    mode: Literal["full", "base", "ges", "3dgs", "2dgs"] = "full"
    """Method variant: full (DP-GES Full), base (SH colour, GES densification), ges (GES baseline),
    3dgs (sorted 3D Gaussians with MCMC densification at the same budget), 2dgs (stage A's 2DGS alone,
    grown to the same budget); the baselines train for the same total iteration count A + B + C."""
    resume: bool = False
    """Continue the run in OUT from its last checkpoint (the configuration must match)."""
    downscale: int = field(default=1, metadata={"min": 1})
    """Divide image sizes by this factor when loading."""
    background: Optional[str] = None
    """Background colour: white or black (default: the dataset's, white for NeRF-Synthetic)."""
    # -- reader options (saved in config.json; eval/render of the run load the data the same way)
    images: Optional[str] = None
    """Image folder inside the scene, e.g. images_4 (COLMAP/LLFF; default: images, or images_N for
    --resolution N when it exists)."""
    resolution: int = field(default=-1, metadata={"min": -1})
    """As 3DGS's -r: 1, 2, 4, 8 divide the image size; a value >= 16 is a target width; -1 = full
    size, but photos wider than 1600 px are scaled to 1600 px width (with a message)."""
    test_every: int = field(default=8, metadata={"min": 0})
    """Real captures: every N-th image (sorted by name) is a test view (LLFF/3DGS llffhold); 0 =
    train on every image (a final model)."""
    undistort: Literal["auto", "never"] = "auto"
    """Distorted cameras (SIMPLE_RADIAL, OPENCV, fisheye ...): auto = undistort once with COLMAP's
    undistorter into a cached copy; never = refuse them."""
    undistort_dir: Optional[Path] = None
    """Where the undistorted copy goes (default: SCENE/undistorted)."""
    iters_a: Optional[int] = field(default=None, metadata={"min": 0})
    """Stage A (2DGS) iterations (modes 2dgs / 3dgs train one stage for A + B + C)."""
    iters_b: Optional[int] = field(default=None, metadata={"min": 0})
    """Stage B (MCMC Gaussians) iterations."""
    iters_c: Optional[int] = field(default=None, metadata={"min": 0})
    """Stage C (joint) iterations."""
    budget: Optional[int] = field(default=None, metadata={"min": 1})
    """Primitive budget N_target = surfels + Gaussians."""
    init_points: Optional[int] = field(default=None, metadata={"min": 1})
    """Random initial points for NeRF-Synthetic scenes without a point cloud."""
    cap_a: Optional[int] = field(default=None, metadata={"min": 1})
    """Stage A (2DGS) densification stops growing beyond this many splats (mode 2dgs: the budget)."""
    num_layers: Optional[int] = field(default=None, metadata={"min": 1, "max": 4})
    """Peeled surfel layers, 1-4."""
    rim_weight: Optional[float] = field(default=None, metadata={"gt": 0, "max": 255})
    """Surfel opacity modulation w in alpha = min(1, w G)."""
    trans_grad: Optional[bool] = None
    """Let the Gaussian pass send gradients to surfel geometry through the transmittance."""
    split: Optional[bool] = None
    """Split Gaussians larger than twice the local surfel margin every split_every iterations."""
    eps_smooth: Optional[bool] = None
    """KNN-median smoothing of the depth margin (off: raw 2(s_u + s_v))."""
    contrib_prune: Optional[bool] = None
    """GES contribution pruning of Gaussians early in stage C (on for GES-style Gaussians, off for
    MCMC ones, spec A13)."""
    eps_factor: float = field(default=2.0, metadata={"gt": 0})
    """Margin constant c in eps = c (s_u + s_v) (spec A7)."""
    colour: Optional[Literal["sb", "sh"]] = None
    """Colour model: sb (spherical beta, 2 lobes) or sh (degree 3)."""
    gaussian_init: Optional[Literal["mcmc", "ges"]] = None
    """Gaussians from stage B MCMC, or from the leftover 2DGS splats as GES does."""
    init_b: Optional[Literal["points", "splats"]] = None
    """Where stage B's Gaussians start: points = the dataset's initial points (SfM,
    or random for NeRF-Synthetic; the paper), splats = the centres and colours of stage A's 2DGS
    splats, which sit on the surfaces already, so a short stage B is not spent condensing fog."""
    lr_scale_c: Optional[float] = field(default=None, metadata={"gt": 0})
    """Multiplier on the stage-C learning rates of Gaussian positions and opacities (1 for paper, >1
    for short schedules, whose few iterations cannot move them far enough otherwise)."""
    lr_surfel_scale_c: Optional[float] = field(default=None, metadata={"min": 0})
    """Stage-C learning rate of the surfel log-scales.  The surfel-scale gradient misses the
    discontinuous effects of a growing disc (its support edge, the layer slots, the Gaussians it
    culls); at the spec's 5e-3 surfels grew by it and the full model lost 1-2 dB on lego
    (docs/METHOD.md §17.1)."""
    surfel_scale_c: Optional[float] = field(default=None, metadata={"gt": 0})
    """Multiply the stage-A surfel scales when stage C starts (paper 1 = copy them).
    A 2DGS splat of opacity 0.9 falls below alpha 0.5 at 1.1 sigma, the w = 30 disc stays opaque to
    2.6 sigma: shrinking keeps the hand-over render closer to stage A's, which a short stage C needs."""
    lambda_s: float = field(default=0.01, metadata={"min": 0})
    """Weight of L_s (surfel-only L1)."""
    lambda_scale: Optional[float] = field(default=None, metadata={"min": 0})
    """Weight of L_scale."""
    lambda_t: float = field(default=0.08, metadata={"min": 0})
    """Weight of L_t (transmittance)."""
    geo: bool = False
    """Add the geometry regulariser L_geo = λ_sd L_sd + λ_sn L_sn + λ_sdn L_sdn in stage C: the surfels'
    blended depth D_s and normal N_s against the stage-A 2DGS maps, and N_s against V(D_s) (METHOD.md §7)."""
    lambda_sd: float = field(default=0.1, metadata={"min": 0})
    """--geo: weight λ4 of L_sd = mean |D_s − D_r| (depth against the stage-A depth)."""
    lambda_sn: float = field(default=0.05, metadata={"min": 0})
    """--geo: weight λ5 of L_sn = mean (1 − N_s·N_r) (normal against the stage-A normal)."""
    lambda_sdn: float = field(default=0.05, metadata={"min": 0})
    """--geo: weight λ6 of L_sdn = mean (1 − N_s·V(D_s)) (normal against the normal of its own depth)."""
    sh_degree: Optional[int] = field(default=None, metadata={"min": 0, "max": 3})
    """Maximum SH degree."""
    checkpoint_every: Optional[int] = field(default=None, metadata={"min": 1})
    """Write a checkpoint every N iterations (and at every stage end)."""
    densify_until_a: Optional[int] = field(default=None, metadata={"min": 0})
    """Stage A densifies until this iteration."""
    eps_recompute_at: Optional[int] = field(default=None, metadata={"min": 0})
    """Stage C iteration at which eps is recomputed (METHOD.md §6)."""
    split_every: Optional[int] = field(default=None, metadata={"min": 1})
    """Stage C large-Gaussian split interval."""
    add_every: Optional[int] = field(default=None, metadata={"min": 1})
    """Stage C error-driven Gaussian addition interval."""
    prune_surfels_every: Optional[int] = field(default=None, metadata={"min": 1})
    """Stage C surfel pruning interval."""
    seed: int = field(default=0, metadata={"min": 0, "max": 2**32-1})
    """Random seed."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Torch device (auto: cuda if available)."""
    backend: Literal["auto", "cpp", "torch"] = "auto"
    """Rasterizer implementation (auto: compiled C++ on CPU, reference on GPU)."""
    threads: int = field(default=0, metadata={"min": 0})
    """CPU threads (0: all cores).  With the compiled kernels they are the kernels' threads and
    torch's own small ops train on one, so the result does not depend on this number; with
    --backend torch they are torch's."""
    log_every: int = field(default=20, metadata={"min": 1})
    """Write a log line every N iterations."""
    reuse_stages: Optional[Path] = field(default=None, metadata={"exists": True})
    """Another run folder whose finished stages this run takes over where the options they read
    agree (e.g. a 2-layer variant reuses the full run's stages A and B); the rest are trained."""
    print_config: bool = False
    """Print the resolved configuration (what OUT/config.json holds: preset, mode and dataset
    defaults filled in) as JSON, and exit without training."""

    @classmethod
    def default_text(cls, name: str) -> str | None:
        """The help text of an option left at ``None``: its default per preset and per mode, as
        :meth:`resolve` fills it in (None: the field has a plain default)."""
        if name == "lambda_scale":
            return "1e-5 bounded (NeRF-Synthetic), 5e-5 unbounded scenes (COLMAP, LLFF, Nerfstudio); mode ges 0"
        by_mode = {m: v[name] for m, v in MODES.items() if name in v}
        by_preset = {p: v[name] for p, v in PRESETS.items() if name in v}
        parts = []
        if by_mode:
            parts.append("mode " + ", ".join(f"{m} {_show(v)}" for m, v in by_mode.items()))
        if by_preset:
            parts.append(("preset " if not by_mode else "otherwise preset ")
                         + ", ".join(f"{p} {_show(v)}" for p, v in by_preset.items()))
        if name == "iters_a":
            parts.append("mode 2dgs A + B + C")
        elif name == "iters_b":
            parts.append("mode 3dgs A + B + C")
        elif name == "cap_a":
            parts.append("mode 2dgs the budget")
        elif name == "densify_until_a":
            parts.append("mode 2dgs scaled with its longer stage A")
        if not parts:
            return None
        unused = [m for m, st in STAGES.items() if not _uses(name, st)]
        return "; ".join(parts) + (f"; unused in mode {', '.join(unused)}" if unused else "")

    def resolve(self, bounded: bool | None = None) -> "TrainConfig":
        """A copy with every ``None`` filled from the mode, the preset and the dataset (the mode
        wins where both name a field: 3dgs starts stage B from points whatever the preset says).

        The baselines train one stage for the full model's total iteration count A + B + C (each
        from the options, else the preset; so the same --iters-a/-b/-c give every mode the same
        total): mode 2dgs ``iters_a = A + B + C``, ``cap_a = budget``, densification
        until the same fraction of the (longer) stage as the preset; mode 3dgs ``iters_b = A + B + C``.
        The stages they skip get 0 iterations."""
        values = dataclasses.asdict(self)
        preset = PRESETS[self.preset]
        total = sum(values[k] if values[k] is not None else preset[k] for k in ("iters_a", "iters_b", "iters_c"))
        if self.mode in BASELINE_STAGE:
            own = f"iters_{BASELINE_STAGE[self.mode]}"
            for k in ("iters_a", "iters_b", "iters_c"):
                values[k] = total if k == own else 0
        if self.mode == "2dgs":
            budget = values["budget"] if values["budget"] is not None else preset["budget"]
            if values["cap_a"] is None:
                values["cap_a"] = budget
            if values["densify_until_a"] is None:
                values["densify_until_a"] = round(preset["densify_until_a"] * values["iters_a"] / preset["iters_a"])
        for src in (MODES[self.mode], preset):
            for k, v in src.items():
                if values.get(k) is None:
                    values[k] = v
        if self.mode in BASELINE_STAGE:  # the stages a baseline skips: their options stay unset (none)
            for k in _unused_options(self.mode):
                values[k] = None
        if values["lambda_scale"] is None and self.mode not in BASELINE_STAGE:
            values["lambda_scale"] = 1e-5 if (bounded is None or bounded) else 5e-5
        cfg = TrainConfig(**values)
        cfg.validate(paths=False)
        return cfg

    def validate(self, paths: bool = True) -> None:
        """Every option in its range (field metadata) and, with ``paths``, the input paths and the
        cross-field rules of ``check``."""
        validate_config(self, paths=paths)

    def check(self) -> None:
        if self.background is not None:
            from dpges.data.dataset import DatasetError, parse_background

            try:
                parse_background(self.background, "white")
            except DatasetError as exc:
                raise OptionError(f"--background {self.background}: {exc}") from None
        check_resolution_option(self.resolution)
        if self.mode == "3dgs" and self.init_b == "splats":
            raise OptionError("--init-b splats: mode 3dgs has no stage A to take splats from; it starts from the "
                              "dataset's points (leave --init-b out)")
        if self.mode == "3dgs" and self.geo:
            raise OptionError("--geo: mode 3dgs has no surfels (no stage A or C) to regularise; leave --geo out")
        if self.mode == "2dgs" and self.colour == "sb":
            raise OptionError("--colour sb: mode 2dgs trains stage A, whose splats use SH colour; leave --colour out")
        if self.mode in BASELINE_STAGE:
            unused = sorted(k for k in _unused_options(self.mode) if getattr(self, k) is not None)
            if unused:
                raise OptionError(f"{', '.join(option_name(k) for k in unused)}: option(s) of a stage mode {self.mode} "
                                  f"does not train (it trains stage {', '.join(STAGES[self.mode])} only); leave them out")
        if self.iters_a == 0 and "A" in STAGES[self.mode]:
            raise OptionError(f"--iters-a 0: mode {self.mode} needs stage A (its surfels); give it at least 1 iteration")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise OptionError(f"OUT {self.out} is a file, not a folder; choose a folder for the run")


def check_resolution_option(resolution: int) -> None:
    """``--resolution``: an OptionError unless a reader takes it (-1, 1, 2, 4, 8 or a width >= 16)."""
    if resolution == -1:
        return
    from dpges.data.dataset import DatasetError
    from dpges.data.resolution import check_resolution

    try:
        check_resolution(resolution)
    except DatasetError as exc:
        raise OptionError(str(exc)) from None


def _show(v) -> str:
    return ("on" if v else "off") if isinstance(v, bool) else str(v)


#: the options only a stage reads (for the help's "unused in mode ..."); the rest apply to all
_STAGE_OPTIONS = {
    "A": {"cap_a", "densify_until_a"},
    "B": {"init_b"},
    "C": {"num_layers", "rim_weight", "trans_grad", "split", "eps_smooth", "contrib_prune", "lr_scale_c",
          "lr_surfel_scale_c",
          "surfel_scale_c", "lambda_scale", "eps_recompute_at", "split_every", "add_every", "prune_surfels_every",
          "gaussian_init"},
}


def _unused_options(mode: str) -> set[str]:
    """The options only read by stages ``mode`` does not train."""
    return {k for st, names in _STAGE_OPTIONS.items() if st not in STAGES[mode] for k in names}


def _uses(name: str, stages: tuple[str, ...]) -> bool:
    owners = [st for st, names in _STAGE_OPTIONS.items() if name in names]
    return not owners or any(st in stages for st in owners)
