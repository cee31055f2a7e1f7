"""The surfel depth margin ε (METHOD.md §6) and surfel-neighbourhood queries.

* Initial value, as GES states it: ε⁰_i = c · (s_u,i + s_v,i) with activated scales and
  c = 2 (the DP-GES supplement; GES's code effectively uses 1.75 — METHOD.md §12-A7).
* KNN smoothing: ε_i = median_{j ∈ KNN16(i)} ε⁰_j over the 16 nearest surfel centres,
  the surfel itself included; the lower middle value for the even count (torch.median),
  METHOD.md §12-A8.
* ``mean_margin_near``: for query points (Gaussian centres), the mean ε of their 16 nearest
  surfels — the large-Gaussian split test of METHOD.md §8.3.

Neighbour search uses scipy's cKDTree (exact, O(N log N)), on CPU copies of the centres.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree


def initial_margin(scales: torch.Tensor, factor: float = 2.0) -> torch.Tensor:
    """ε⁰ = factor · (s_u + s_v).  ``scales``: (N,2) activated surfel scales -> (N,)."""
    return factor * scales[:, 0] + factor * scales[:, 1]


def _knn(points: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    tree = cKDTree(points)
    _, idx = tree.query(queries, k=k)
    return np.asarray(idx).reshape(len(queries), k)


@torch.no_grad()
def knn_median_margin(means: torch.Tensor, eps0: torch.Tensor, k: int = 16) -> torch.Tensor:
    """ε_i = median of ε⁰ over the k nearest surfels of i (self included).

    Args:
        means: (N,3) surfel centres.  eps0: (N,) initial margins.  k: neighbours (clamped to N).
    Returns:
        (N,) smoothed margins on ``eps0``'s device and dtype.
    """
    n = means.shape[0]
    if n == 0:
        return eps0.clone()
    k = min(k, n)
    idx = _knn(means.detach().cpu().double().numpy(), means.detach().cpu().double().numpy(), k)
    neigh = eps0.detach()[torch.from_numpy(idx).to(eps0.device)]  # (N,k)
    return neigh.median(dim=1).values


def compute_margin(means: torch.Tensor, scales: torch.Tensor, *, factor: float = 2.0, k: int = 16,
                   smooth: bool = True) -> torch.Tensor:
    """The margin used by DP-GES: KNN-median-smoothed ``initial_margin`` (or raw if not ``smooth``)."""
    eps0 = initial_margin(scales.detach(), factor)
    return knn_median_margin(means, eps0, k) if smooth else eps0


@torch.no_grad()
def mean_margin_near(queries: torch.Tensor, surfel_means: torch.Tensor, eps: torch.Tensor, k: int = 16) -> torch.Tensor:
    """ε̄ for each query point: the mean ε of its k nearest surfel centres.  (M,3) -> (M,)."""
    if surfel_means.shape[0] == 0 or queries.shape[0] == 0:
        return torch.full((queries.shape[0],), float("inf"), dtype=eps.dtype, device=queries.device)
    k = min(k, surfel_means.shape[0])
    idx = _knn(surfel_means.detach().cpu().double().numpy(), queries.detach().cpu().double().numpy(), k)
    return eps.detach()[torch.from_numpy(idx).to(eps.device)].mean(dim=1).to(queries.device)
