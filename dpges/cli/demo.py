"""``dpges demo``: the README's main job on the built-in default scene.

Today it generates the procedural scene, reads it back through the same dataset reader a
user's data goes through, and prints what the scene contains.  The training issue extends it
to train with the ``cpu`` preset, evaluate and print a summary table.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path


@dataclass
class DemoConfig:
    """Build the built-in synthetic scene, load it as a dataset and summarise it."""

    out_dir: Path = Path("dpges-demo")
    """Folder for everything the demo writes (the scene goes to OUT_DIR/scene)."""
    width: int = 128
    """Image width and height of the generated scene, in pixels."""
    num_train: int = 40
    """Number of training views."""
    num_test: int = 10
    """Number of test views."""
    seed: int = 0
    """Random seed of the scene generator."""


def run_demo(cfg: DemoConfig) -> int:
    from dpges.data.dataset import load_dataset
    from dpges.data.synth import SynthConfig, generate_scene

    t0 = time.perf_counter()
    scene_dir = Path(cfg.out_dir) / "scene"
    print(f"[1/2] generating the built-in scene in {scene_dir} ...", flush=True)
    generate_scene(
        SynthConfig(
            out_dir=scene_dir, width=cfg.width, height=cfg.width, num_train=cfg.num_train,
            num_test=cfg.num_test, seed=cfg.seed, overwrite=True,
        )
    )
    print("[2/2] reading it back with the dataset reader ...", flush=True)
    data = load_dataset(scene_dir)
    cam = data.train[0].camera
    img = data.image(data.train[0])
    rows = [
        ("layout", data.kind),
        ("train / test views", f"{len(data.train)} / {len(data.test)}"),
        ("image size", f"{cam.width} x {cam.height}"),
        ("focal (px)", f"{cam.fx:.2f}"),
        ("background", str(tuple(round(c, 3) for c in data.background))),
        ("initial points", f"{len(data.points)}"),
        ("scene extent", f"{data.scene_extent:.3f}"),
        ("first image mean RGB", ", ".join(f"{v:.3f}" for v in img.reshape(-1, 3).mean(0).tolist())),
        ("time", f"{time.perf_counter() - t0:.1f} s"),
    ]
    width = max(len(k) for k, _ in rows)
    print()
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    print()
    print(f"Scene written to {scene_dir}. Training on it arrives with `dpges train` (issue 4).")
    return 0
