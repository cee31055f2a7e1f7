"""Joint-stage density control (METHOD.md §8.3) against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from dpges.scene.params import rgb_to_sh
from dpges.train.densify import (TrainingError, additions_per_call, new_gaussians_at, prune_gaussians_by_score,
                                 prune_surfels, sample_error_pixels, split_large_gaussians)
from dpges.train.optim import ParamStore


def _store(n_g=3, n_s=2):
    t = {
        "g.means": torch.tensor([[0.0, 0, 0], [5, 0, 0], [10, 0, 0]])[:n_g],
        "g.quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n_g, 1),
        "g.log_scales": torch.log(torch.tensor([[0.1, 0.1, 0.1], [1.0, 2.0, 3.0], [0.1, 0.1, 0.1]]))[:n_g],
        "g.opacity_raw": torch.tensor([0.3, 0.7, 0.9])[:n_g],
        "g.sh_dc": torch.arange(n_g * 3.0).reshape(n_g, 1, 3),
        "s.means": torch.tensor([[0.0, 0, 0], [5, 0, 0]])[:n_s],
        "s.log_scales": torch.log(torch.tensor([[0.1, 0.1], [0.5, 0.5]]))[:n_s],
        "s.eps": torch.tensor([0.25, 0.5])[:n_s],
    }
    return ParamStore(t, {k: 1e-3 for k in t if k != "s.eps"})


def test_split_selects_by_twice_mean_knn_eps_and_makes_two_children():
    store = _store()
    # k=1: Gaussian 0 -> surfel 0 (eps .25): mean scale .1 < .5 keep; Gaussian 1 -> surfel 1 (eps .5):
    # mean scale 2 > 1 split; Gaussian 2 -> surfel 1 (eps .5): .1 < 1 keep.
    gen = torch.Generator().manual_seed(0)
    n = split_large_gaussians(store, store["s.means"], store["s.eps"], k=1, generator=gen)
    assert n == 1
    assert store["g.means"].shape[0] == 4  # 3 - 1 + 2
    # survivors first (order kept), children appended
    assert torch.equal(store["g.opacity_raw"][:2], torch.tensor([0.3, 0.9]))
    assert torch.equal(store["g.opacity_raw"][2:], torch.tensor([0.7, 0.7]))
    assert torch.allclose(torch.exp(store["g.log_scales"][2:]), torch.tensor([1.0, 2.0, 3.0]).repeat(2, 1) / 1.6)
    assert torch.equal(store["g.sh_dc"][2:], torch.tensor([[[3.0, 4, 5]], [[3.0, 4, 5]]]))
    # children are sampled around the parent with its (identity-rotated) scales
    off = store["g.means"][2:] - torch.tensor([5.0, 0, 0])
    assert (off.abs() < torch.tensor([1.0, 2.0, 3.0]) * 5).all() and not torch.equal(off[0], off[1])
    # k=2: Gaussian 1's eps_bar = mean(.25,.5) = .375 -> still split; nothing else changes
    store2 = _store()
    assert split_large_gaussians(store2, store2["s.means"], store2["s.eps"], k=2) == 1


def test_prune_surfels_by_coverage_and_size():
    store = _store()
    cover = torch.tensor([0, 100])
    assert prune_surfels(store, cover, cover_threshold=0, extent=100.0) == 1
    assert torch.equal(store["s.means"], torch.tensor([[5.0, 0, 0]]))
    # size rule: max scale .5 > 0.06 * extent(5) = .3 -> would prune the last surfel -> error, data kept
    with pytest.raises(TrainingError, match="every surfel"):
        prune_surfels(store, torch.tensor([100]), cover_threshold=0, extent=5.0)
    assert store["s.means"].shape[0] == 1


def test_prune_gaussians_by_score():
    store = _store()
    assert prune_gaussians_by_score(store, torch.tensor([0.01, 0.5, 0.02])) == 1  # 0.02 is not < 0.02
    assert torch.equal(store["g.opacity_raw"], torch.tensor([0.7, 0.9]))


def test_new_gaussians_scale_opacity_colour():
    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    like = _store().prefix("g")
    rows = new_gaussians_at(pts, like, generator=torch.Generator().manual_seed(0))
    # point 0: its 3 nearest are at distances 1, 2, 3 -> scale = .5 sqrt((1+4+9)/3)
    assert math.isclose(torch.exp(rows["log_scales"][0, 0]).item(), 0.5 * math.sqrt(14 / 3), rel_tol=1e-5)
    assert torch.equal(rows["log_scales"][:, 0], rows["log_scales"][:, 2])  # isotropic
    assert torch.equal(rows["opacity_raw"], torch.full((4,), 0.5))
    assert torch.allclose(rows["sh_dc"], torch.full((4, 1, 3), float(rgb_to_sh(0.0))))  # black
    assert set(rows) == set(like)


def test_new_gaussians_scale_from_existing_neighbours():
    pts = torch.tensor([[0.0, 0, 0], [10.0, 0, 0]])
    existing = torch.tensor([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3], [10.1, 0, 0], [10, 0.1, 0], [10, 0, 0.1]])
    rows = new_gaussians_at(pts, _store().prefix("g"), existing=existing)
    # point 0: nearest 3 of existing ∪ new are at .1, .2, .3 -> .5 sqrt((.01+.04+.09)/3)
    assert math.isclose(torch.exp(rows["log_scales"][0, 0]).item(), 0.5 * math.sqrt(0.14 / 3), rel_tol=1e-5)
    assert math.isclose(torch.exp(rows["log_scales"][1, 0]).item(), 0.5 * 0.1, rel_tol=1e-5)
    # without the existing points the two new points only see each other (distance 10)
    alone = new_gaussians_at(pts, _store().prefix("g"))
    assert math.isclose(torch.exp(alone["log_scales"][0, 0]).item(), 5.0, rel_tol=1e-5)


def test_error_sampling_follows_error():
    err = torch.zeros(4, 4)
    err[1, 2] = 3.0
    err[3, 0] = 1.0
    idx = sample_error_pixels(err, 4000, torch.Generator().manual_seed(0))
    frac = (idx == 1 * 4 + 2).float().mean().item()
    assert set(idx.tolist()) == {6, 12} and abs(frac - 0.75) < 0.03
    assert sample_error_pixels(torch.zeros(3, 3), 10).numel() == 0


def test_additions_per_call():
    assert additions_per_call(1000, 400, 400) == 60       # ceil(600/10)
    assert additions_per_call(1000, 980, 400) == 20       # capped by the budget
    assert additions_per_call(1000, 1000, 400) == 0
