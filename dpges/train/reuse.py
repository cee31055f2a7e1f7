"""``dpges train --reuse-stages RUN``: take over the finished stages of another run whose options
agree, instead of training them again (what makes ablation tables affordable on a CPU: the 2/4
layer, no-transmittance-gradient, no-L_s ... variants all share stages A and B with the full model;
base and ges share stage A).

A stage's result depends only on the options it reads (``STAGE_READS``) and on the dataset, and
each stage seeds its own generators from ``--seed`` (stage_a/b/c), so a reused result is the one
this run would have computed with the build that computed it (training is bit-identical across
thread counts; another instruction set rounds differently, docs/METHOD.md §17).  The stage key is
checked by ``tests/test_reuse.py``: the options a stage actually reads while it trains must all
be in its key.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from dpges.atomic import atomic_write_json

from .densify import TrainingError

#: the dataset options every stage sees through the loaded data (undistort_dir is only a place)
_READER = ("downscale", "background", "images", "resolution", "test_every", "undistort", "init_points")

#: options each stage's result depends on (beyond the dataset); B includes A's because it may
#: start from A's splats.  "mode" enters as the mode's effect on the stage (``_mode_effect``).
STAGE_READS: dict[str, tuple[str, ...]] = {
    "A": _READER + ("seed", "preset", "iters_a", "cap_a", "densify_until_a", "sh_degree", "geo"),
}
STAGE_READS["B"] = STAGE_READS["A"] + ("iters_b", "init_b", "budget", "colour")


def _mode_effect(mode: str, stage: str) -> str:
    """What the mode changes in a stage: the 2dgs baseline's stage A keeps every splat and
    subsamples its start; the 3dgs baseline's stage B grows to the whole budget."""
    if stage == "A":
        return "2dgs" if mode == "2dgs" else "dpges"
    return "3dgs" if mode == "3dgs" else "dpges"


def stage_key(cfg: dict, stage: str) -> dict:
    """The options (a resolved config.json dict) that decide ``stage``'s result."""
    key = {k: cfg.get(k) for k in STAGE_READS[stage]}
    key["mode_effect"] = _mode_effect(str(cfg.get("mode")), stage)
    return key


def adopt_stages(cfg, out: Path, names: list[str], stages_info: dict) -> list[str]:
    """Copy into ``out/checkpoints`` the finished results of ``cfg.reuse_stages``'s stages that
    this run would compute identically, in order, stopping at the first that differs (a later
    stage depends on the earlier ones).  Updates ``stages_info`` (with ``reused_from``); returns
    the stage names taken over."""
    from dpges.configs import config_to_dict
    from dpges.data.fingerprint import fingerprint_differences

    src = Path(cfg.reuse_stages)
    if src.resolve() == out.resolve():
        raise TrainingError(f"--reuse-stages {src}: that is this run's own folder; name another run")
    try:
        src_cfg = json.loads((src / "config.json").read_text())
        src_data = json.loads((src / "dataset.json").read_text())
        src_stages = json.loads((src / "stages.json").read_text()) if (src / "stages.json").exists() else {}
    except FileNotFoundError as exc:
        raise TrainingError(f"--reuse-stages {src}: {exc.filename} is missing; name a dpges training run folder") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise TrainingError(f"--reuse-stages {src}: unreadable run files ({exc})") from None
    here = json.loads((out / "dataset.json").read_text())
    if fingerprint_differences(src_data, here):
        print(f"dpges train: --reuse-stages {src} was trained on other data; training every stage here",
              file=sys.stderr)
        return []
    mine = config_to_dict(cfg)
    taken = []
    for name in names:
        if name not in STAGE_READS:
            break
        dst = out / "checkpoints" / f"stage_{name}_result.pt"
        if dst.exists():
            taken.append(name)  # taken over (or trained) by an earlier call of this run
            continue
        res = src / "checkpoints" / f"stage_{name}_result.pt"
        if stage_key(src_cfg, name) != stage_key(mine, name) or not res.exists():
            break
        # the stage's last state too (``dpges mesh --surfels stage-a`` reads stage A's), then its result
        for f in (src / "checkpoints" / f"stage_{name}.pt", res):
            if f.exists():
                target = out / "checkpoints" / f.name
                tmp = target.with_name(f".{target.name}.reuse.tmp")
                shutil.copyfile(f, tmp)
                tmp.replace(target)
        theirs = src_stages.get(name, {})
        stages_info[name] = {"done": True, "iterations": theirs.get("iterations"), "seconds": theirs.get("seconds", 0.0),
                             "reused_from": str(src),
                             **{k: theirs[k] for k in ("test_psnr", "test_psnr_start") if k in theirs}}
        atomic_write_json(out / "stages.json", stages_info)
        print(f"dpges train: stage {name} reused from {src} (the options it reads agree)", file=sys.stderr)
        taken.append(name)
    return taken
