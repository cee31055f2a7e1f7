"""Open a model for rendering: a model.ply or a run folder -> primitives + render settings,
with the errors a user can act on (``dpges render``, ``eval``, ``view``, ``bench fps``).

Render settings come from the file itself (``comment dpges render``, :mod:`dpges.scene.settings`);
a dpges file older than that comment takes layers and w from the run's config.json beside it,
else the DP-GES defaults; GES's own files render in GES mode. Rows with NaN/inf parameters
are skipped and counted, never rendered.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from dpges.scene.params import Model, SceneError
from dpges.scene.settings import RenderSettings

__all__ = ["OpenedModel", "open_model", "find_model", "settings_from_config", "mean_up"]


def mean_up(cameras) -> "np.ndarray":
    """The scene's up direction as the cameras see it: the mean of their -y axes (OpenCV), unit."""
    import numpy as np

    up = -np.mean(np.stack([np.asarray(c.R)[1] for c in cameras]), 0)
    n = float(np.linalg.norm(up))
    return up / n if n > 1e-9 else -np.asarray(cameras[0].R)[1]


@dataclass
class OpenedModel:
    model: Model
    settings: RenderSettings
    """Resolved render settings (never None)."""
    path: Path
    """The model.ply read."""
    run_config: dict = field(default_factory=dict)
    """The run's config.json beside the file ({} when there is none)."""
    skipped: int = 0
    """Rows dropped because they held NaN/inf."""
    settings_source: str = "file"
    """Where the settings came from: file, GES file, config.json, defaults."""

    def dataset(self, data=None, overrides=None):
        """The run's dataset (or ``data``, a folder that overrides it) loaded as the run loaded it
        (the reader options saved in its config.json: downscale, background, images, resolution,
        test_every, undistort; ``overrides``, a config or dict, replaces those it sets), with no
        initial points; None when no dataset is known."""
        path = data or self.run_config.get("data")
        if path is None:
            return None
        from dpges.data.dataset import DatasetError, load_dataset
        from dpges.data.reader_options import reader_options

        if data is None and not Path(path).exists():
            raise DatasetError(f"the run's dataset {path} (from its config.json) is not there; pass --data "
                               "DATASET_FOLDER (the same scene, moved)")

        return load_dataset(path, num_random_points=0, **reader_options(self.run_config, overrides))

    def require_dpges(self, what: str) -> None:
        """SceneError unless the model is a DP-GES model (surfels + Gaussians, no sorting):
        ``what`` (the OpenGL viewer, the web export, ...) cannot draw a sorted baseline."""
        if self.settings.kind != "dpges":
            raise SceneError(f"{self.path} is a {self.settings.kind} baseline model (sorted splatting); {what} draws "
                             "DP-GES models only, which need no sorting. Render it with `dpges render MODEL OUT` or "
                             "score it with `dpges eval` (the offline renderer draws the baselines)")

    def describe(self) -> str:
        m, s = self.model, self.settings
        if s.kind != "dpges":
            return f"{self.path}: {m.num_gaussians} {s.kind} primitives (sorted baseline), settings from {self.settings_source}"
        bits = [f"{m.num_surfels} surfels + {m.num_gaussians} Gaussians", f"{s.num_layers} layer(s), w = {s.rim_weight:g}",
                f"settings from {self.settings_source}"]
        if self.skipped:
            bits.append(f"{self.skipped} row(s) with NaN/inf skipped")
        return f"{self.path}: " + ", ".join(bits)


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
            raise FileNotFoundError(f"{ply} does not exist (expected a model.ply or a training run folder)")
    cfg = {}
    if cfg_path.exists():
        try:
            cfg = json.loads(cfg_path.read_text())
        except (OSError, ValueError) as exc:
            raise SceneError(f"{cfg_path}: not a readable run configuration ({exc}); move it away to render "
                             f"{ply} with the settings it records") from None
    return ply, cfg


def settings_from_config(cfg: dict) -> RenderSettings:
    """Render settings of a run from its config.json (for model files that do not record them)."""
    bg = cfg.get("background")
    bg = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}.get(bg) if isinstance(bg, str) else None
    kind = cfg.get("mode") if cfg.get("mode") in ("3dgs", "2dgs") else "dpges"
    return RenderSettings(num_layers=int(cfg.get("num_layers") or 3), rim_weight=float(cfg.get("rim_weight") or 30.0),
                          background=bg, kind=kind)


def open_model(path: Path, *, quiet: bool = False) -> OpenedModel:
    """Read ``path`` (model.ply or run folder) for rendering; raises FileNotFoundError / SceneError."""
    from dpges.scene.ply import load_ply_skipping_nonfinite

    ply, cfg = find_model(path)
    model, skipped = load_ply_skipping_nonfinite(ply)
    if model.settings is not None:
        settings = model.settings
        source = "the file" if model.settings != RenderSettings.ges() else "the file (GES layout: GES mode)"
    elif cfg:
        settings, source = settings_from_config(cfg), "config.json"
    else:
        settings, source = RenderSettings(), "defaults"
    if model.num_primitives == 0:
        raise SceneError(f"{ply}: the model has no primitives{' left after skipping NaN rows' if skipped else ''}; "
                         "nothing to render")
    opened = OpenedModel(model=model, settings=settings, path=ply, run_config=cfg, skipped=skipped,
                         settings_source=source)
    dpges_model = settings.kind == "dpges"  # a baseline's model (3dgs, 2dgs) has Gaussians only
    if not quiet and (skipped or dpges_model and (not model.num_surfels or not model.num_gaussians)):
        what = []
        if skipped:
            what.append(f"skipped {skipped} row(s) with NaN/inf parameters")
        if not model.num_surfels and dpges_model:
            what.append("the model has no surfels (rendering the Gaussians alone)")
        if not model.num_gaussians and dpges_model:
            what.append("the model has no Gaussians (rendering the surfels alone)")
        print(f"dpges: {ply}: " + "; ".join(what), file=sys.stderr)
    return opened
