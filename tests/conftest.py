"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest


def pytest_sessionstart(session):
    """On a fresh machine the C++ kernels compile side by side in the background while
    the first tests run, instead of one after another at first use."""
    from dpges.kernels._build import prebuild

    prebuild()


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """A 48x48 built-in synthetic scene (8 train, 2 test views)."""
    from dpges.data.synth import SynthConfig, generate_scene

    root = tmp_path_factory.mktemp("glscene") / "scene"
    generate_scene(SynthConfig(out_dir=root, width=48, height=48, num_train=8, num_test=2, seed=3, num_points=3000))
    return root


def _train(scene, out, mode):
    from dpges.train.config import TrainConfig
    from dpges.train.pipeline import train

    # stage A long enough for ~190 surfels (the tiny preset's 120 iterations leave one or two)
    summary = train(TrainConfig(data=scene, out=out, preset="tiny", mode=mode, iters_a=600, iters_b=100,
                                iters_c=150, budget=3000, threads=2), progress=False)
    assert summary["finished"] and summary["n_surfels"] >= 50 and summary["n_gaussians"] >= 200
    return out


@pytest.fixture(scope="session")
def tiny_full_run(tiny_scene, tmp_path_factory):
    """A trained tiny full-mode run (about 10 s): its folder."""
    return _train(tiny_scene, tmp_path_factory.mktemp("glrun") / "full", "full")


@pytest.fixture(scope="session")
def tiny_ges_run(tiny_scene, tmp_path_factory):
    """A trained tiny GES-mode run: its folder."""
    return _train(tiny_scene, tmp_path_factory.mktemp("glrun") / "ges", "ges")
