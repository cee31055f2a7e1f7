"""Adaptive density control of the joint stage (METHOD.md §8.3), on a :class:`ParamStore`.

Row operations on the ``"s."`` (surfels) and ``"g."`` (Gaussians) parameter groups:

* ``split_large_gaussians`` — a Gaussian whose mean activated scale exceeds ``factor`` times
  the mean ε of its 16 nearest surfels is replaced by 2 children at μ + R (s ⊙ z), z ~ N(0, I),
  with scales s / (0.8 · 2) and the parent's rotation, opacity and colour (3DGS split).
* ``prune_surfels`` — surfels whose max first-layer pixel coverage since the last prune is
  ≤ the threshold, or whose largest scale exceeds 0.06 · scene extent (GES thresholds).
* ``prune_gaussians_by_score`` — GES contribution pruning (score < 0.02).
* ``new_gaussians_at`` + ``sample_error_pixels`` — GES error-driven addition: pixels drawn
  ∝ squared RGB error, lifted to 3D with the current layer-1 surfel depth; new Gaussians are
  isotropic with scale ½ sqrt(mean squared distance to the 3 nearest new points), a random
  unnormalised quaternion, linear opacity 0.5, black DC, zero higher SH (and zero SB lobes).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from dpges.kernels.projection import quat_to_rotmat
from dpges.scene.margin import mean_margin_near
from dpges.scene.params import rgb_to_sh

from .optim import ParamStore


class TrainingError(RuntimeError):
    """Training cannot continue (NaN loss, empty primitive set, ...); the message says why."""


@torch.no_grad()
def split_large_gaussians(store: ParamStore, surfel_means: torch.Tensor, surfel_eps: torch.Tensor, *,
                          k: int = 16, factor: float = 2.0, n_children: int = 2,
                          generator: torch.Generator | None = None) -> int:
    """Split oversized Gaussians (METHOD.md §8.3, supplement §9).  Returns the number of parents split."""
    g = store.prefix("g")
    if g["means"].shape[0] == 0 or surfel_means.shape[0] == 0:
        return 0
    scales = torch.exp(g["log_scales"])
    eps_bar = mean_margin_near(g["means"], surfel_means, surfel_eps, k).to(scales)
    sel = scales.mean(dim=1) > factor * eps_bar
    n = int(sel.sum())
    if n == 0:
        return 0
    s = scales[sel].repeat(n_children, 1)
    R = quat_to_rotmat(g["quats"][sel]).repeat(n_children, 1, 1)
    z = torch.randn(s.shape, generator=generator, dtype=s.dtype, device="cpu").to(s.device)
    children = {}
    for name, t in g.items():
        children[name] = t[sel].repeat((n_children,) + (1,) * (t.dim() - 1))
    children["means"] = children["means"] + (R @ (s * z)[..., None])[..., 0]
    children["log_scales"] = torch.log(s / (0.8 * n_children))
    store.keep("g", ~sel)
    store.append("g", children)
    return n


@torch.no_grad()
def prune_surfels(store: ParamStore, cover_max: torch.Tensor, *, cover_threshold: float, extent: float,
                  max_scale_ratio: float = 0.06) -> int:
    """Remove surfels with max layer-1 coverage ≤ ``cover_threshold`` or max scale > ratio·extent."""
    s = store.prefix("s")
    big = torch.exp(s["log_scales"]).max(dim=1).values > max_scale_ratio * extent
    sel = (cover_max <= cover_threshold) | big
    n = int(sel.sum())
    if n == s["means"].shape[0] and n > 0:
        raise TrainingError(
            "surfel pruning would remove every surfel (none is ever the first layer with enough pixels); "
            "check the cameras/background, or lower the coverage threshold"
        )
    if n:
        store.keep("s", ~sel)
    return n


@torch.no_grad()
def prune_gaussians_by_score(store: ParamStore, score: torch.Tensor, threshold: float = 0.02) -> int:
    sel = score < threshold
    n = int(sel.sum())
    if n == score.shape[0] and n > 0:
        raise TrainingError("contribution pruning would remove every Gaussian")
    if n:
        store.keep("g", ~sel)
    return n


def sample_error_pixels(err: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw ``n`` flat pixel indices with probability ∝ ``err`` (H,W) (inverse-CDF sampling)."""
    w = err.reshape(-1).clamp_min(0).double().cpu()
    if n <= 0 or float(w.sum()) <= 0:
        return torch.zeros(0, dtype=torch.long)
    return torch.multinomial(w, n, replacement=True, generator=generator)


@torch.no_grad()
def new_gaussians_at(points: torch.Tensor, like: dict[str, torch.Tensor], *,
                     existing: torch.Tensor | None = None,
                     generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Rows for new Gaussians at ``points`` (P,3), shaped like the fields in ``like`` (store.prefix("g")).

    Scale = ½ sqrt(mean squared distance to the 3 nearest neighbours).  GES searches the new
    points only, which is fine when it adds ~10^5 points at once; we add a few hundred per call
    on CPU budgets, so neighbours among the new points are far apart and the new Gaussians came
    out huge (dark blobs of opacity 0.5 that the small joint-stage opacity lr cannot remove in a
    short schedule).  With ``existing`` (M,3) (the current Gaussian centres), neighbours are
    searched among existing ∪ new points, so the new Gaussians match the local density.
    """
    p = points.shape[0]
    dev, dt = points.device, points.dtype
    pool = points if existing is None or existing.shape[0] == 0 else torch.cat([existing.to(points), points], 0)
    if p >= 1 and pool.shape[0] >= 2:
        kq = min(4, pool.shape[0])
        d, _ = cKDTree(pool.double().cpu().numpy()).query(points.double().cpu().numpy(), k=kq)
        d2 = np.mean(np.asarray(d).reshape(p, kq)[:, 1:] ** 2, axis=1)
        d2 = np.maximum(d2, 1e-14)
    else:
        d2 = np.full(p, 1e-4)
    scale = 0.5 * np.sqrt(d2)
    rows = {
        "means": points.clone(),
        "quats": torch.rand((p, 4), generator=generator).to(dev, dt) + 1e-3,
        "log_scales": torch.from_numpy(np.log(scale)).to(dev, dt)[:, None].expand(p, 3).clone(),
        "opacity_raw": torch.full((p,), 0.5, device=dev, dtype=dt),
    }
    for name, t in like.items():
        if name in rows:
            continue
        shape = (p,) + tuple(t.shape[1:])
        if name == "sh_dc":
            rows[name] = torch.full(shape, float(rgb_to_sh(0.0)), device=dev, dtype=dt)
        else:  # sh_rest, sb: zero
            rows[name] = torch.zeros(shape, device=dev, dtype=dt)
    return rows


def additions_per_call(budget: int, n_now: int, n_start: int, calls: int = 10) -> int:
    """N_add = min(budget − N, ceil((budget − N_0)/calls)) (METHOD.md §8.3)."""
    if n_now >= budget:
        return 0
    return int(min(budget - n_now, math.ceil(max(budget - n_start, 0) / calls)))
