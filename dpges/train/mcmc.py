"""3DGS-MCMC densification on a :class:`ParamStore` (stage B, METHOD.md §8.2).

The Gaussians of one prefix (``"g."``: ``means``, ``quats``, ``log_scales``, ``opacity_raw`` (a
sigmoid logit), colour fields) are treated as samples of an MCMC chain (3DGS-MCMC, Kheradmand
et al. 2024; DBS keeps it): dead samples are *relocated* onto live ones, the set *grows* by
copying live ones, and every step adds opacity-gated *position noise*.

Moving or copying a Gaussian must not change the rendered image (to first order).  When one
Gaussian of opacity o and scales s is replaced by N = n + 1 identical ones at the same place
(the source plus n copies), 3DGS-MCMC requires that the alpha they composite to along any ray
equals the old one, which gives

    o' = 1 − (1 − o)^{1/N}                                                  (opacity)
    s' = o / D · s,   D = Σ_{i=1}^{N} Σ_{k=0}^{i−1} C(i−1, k) (−1)^k o'^{k+1} / sqrt(k+1)   (scale)

(the covariance scales by (o/D)^2).  By the hockey-stick identity Σ_{i=k+1}^{N} C(i−1, k) =
C(N, k+1), so D = Σ_{j=1}^{N} C(N, j) (−1)^{j−1} o'^j / sqrt(j), which is what
:func:`relocation_update` evaluates (in float64: the alternating sum cancels badly in float32
when N o' is large).  N is clamped to ``N_MAX`` = 51 as in 3DGS-MCMC.  o' is then clamped to
[min_opacity, 1 − eps] (eps = float32 machine epsilon) for the source and the copies.

Sampling is multinomial ∝ opacity with replacement, drawn with the caller's ``torch.Generator``
on the CPU so a run resumes bit-for-bit.  The Adam moments of every touched row (relocation:
sources and destinations; growth: sources; appended rows start at zero) are reset.  (3DGS-MCMC
resets the sources; we also reset the destinations of a relocation, whose moments belong to the
dead Gaussian that was there.)
"""

from __future__ import annotations

import math

import torch

from dpges.kernels.projection import quat_to_rotmat

from .densify import TrainingError
from .optim import ParamStore

#: largest number of Gaussians one source is split into (3DGS-MCMC's binomial table size).
N_MAX = 51
#: opacity at or below which a Gaussian is dead, and the floor of updated opacities.
MIN_OPACITY = 0.005
#: upper clamp of updated opacities is 1 − this (float32 machine epsilon, as 3DGS-MCMC).
OPACITY_EPS = float(torch.finfo(torch.float32).eps)

_BINOMS: torch.Tensor | None = None


def _binomials() -> torch.Tensor:
    """(N_MAX + 1, N_MAX + 1) float64 table C(n, j) (0 for j > n), exact from math.comb."""
    global _BINOMS
    if _BINOMS is None:
        _BINOMS = torch.tensor([[float(math.comb(n, j)) for j in range(N_MAX + 1)] for n in range(N_MAX + 1)],
                               dtype=torch.float64)
    return _BINOMS


def relocation_update(opacities: torch.Tensor, scales: torch.Tensor, ratios: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """3DGS-MCMC opacity and scale of each of N identical Gaussians replacing one.

    Args:
        opacities: (M,) activated opacity o of each source (in (0, 1)).
        scales: (M,3) activated scales s of each source.
        ratios: (M,) integer N ≥ 1, the number of Gaussians the source becomes (itself + copies);
            clamped to [1, N_MAX].
    Returns:
        (o' (M,), s' (M,3)) in the input dtype: o' = 1 − (1 − o)^{1/N}, s' = (o / D) s with D
        as in the module docstring (not clamped; the callers clamp o').
    """
    dt = opacities.dtype
    o = opacities.detach().double()
    n = ratios.detach().long().clamp(1, N_MAX).to(o.device)
    o_new = 1.0 - torch.pow(1.0 - o, 1.0 / n.double())
    j = torch.arange(1, N_MAX + 1, dtype=torch.float64, device=o.device)  # (J,)
    binom = _binomials().to(o.device)[n][:, 1:]  # (M, J) C(N, j), zero for j > N
    sign = torch.where(j.long() % 2 == 1, 1.0, -1.0).to(o)  # (−1)^{j−1}
    terms = binom * sign * torch.pow(o_new[:, None], j) / torch.sqrt(j)
    denom = terms.sum(1)
    coeff = o / denom
    return o_new.to(dt), (coeff[:, None] * scales.detach().double()).to(scales.dtype)


def _sample(weights: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """n indices drawn with replacement ∝ weights (CPU, float64 for a stable normalisation)."""
    w = weights.detach().double().cpu()
    return torch.multinomial(w / w.sum(), n, replacement=True, generator=generator)


@torch.no_grad()
def _split_sources(store: ParamStore, prefix: str, sources: torch.Tensor, min_opacity: float) -> None:
    """Write the relocation update of ``sources`` (long (M,), repeats allowed) into the store."""
    t = store.prefix(prefix)
    raw, log_s = t["opacity_raw"], t["log_scales"]
    n_rows = raw.shape[0]
    counts = torch.bincount(sources, minlength=n_rows)
    ratios = counts[sources] + 1
    src = sources.to(raw.device)
    o_new, s_new = relocation_update(torch.sigmoid(raw[src]), torch.exp(log_s[src]), ratios)
    o_new = o_new.clamp(min_opacity, 1.0 - OPACITY_EPS)
    # Repeated sources get identical values, so the order of the scattered writes is irrelevant.
    raw[src] = torch.logit(o_new)
    log_s[src] = torch.log(s_new)


@torch.no_grad()
def relocate_dead(store: ParamStore, prefix: str = "g", *, min_opacity: float = MIN_OPACITY,
                  generator: torch.Generator | None = None) -> int:
    """Move every dead Gaussian (opacity ≤ ``min_opacity``) onto a live one drawn ∝ opacity.

    The sources get o', s' of :func:`relocation_update` with N = 1 + (times drawn); each dead
    row becomes an exact copy of its (updated) source.  The count is unchanged.  Returns the
    number of relocated rows.
    """
    t = store.prefix(prefix)
    op = torch.sigmoid(t["opacity_raw"])
    dead = (op <= min_opacity).cpu()
    n_dead = int(dead.sum())
    if n_dead == 0:
        return 0
    alive = torch.nonzero(~dead)[:, 0]
    if alive.numel() == 0:
        raise TrainingError(f"stage B: all {dead.numel()} Gaussians have opacity <= {min_opacity} "
                            "(nothing left to relocate onto); check the data/background or lower the learning rates")
    dead_idx = torch.nonzero(dead)[:, 0]
    sources = alive[_sample(op.cpu()[alive], n_dead, generator)]
    _split_sources(store, prefix, sources, min_opacity)
    dst, src = dead_idx.to(op.device), sources.to(op.device)
    for v in store.prefix(prefix).values():
        v[dst] = v[src]
    store.reset_moments(prefix, torch.cat([src, dst]))
    return n_dead


@torch.no_grad()
def grow(store: ParamStore, cap: int, prefix: str = "g", *, rate: float = 0.05, min_opacity: float = MIN_OPACITY,
         generator: torch.Generator | None = None) -> int:
    """Add min(cap, ⌊(1 + rate) N⌋) − N copies of Gaussians drawn ∝ opacity (3DGS-MCMC ``add_new_gs``).

    Sources are updated as in :func:`relocate_dead`, the copies are appended (zero Adam moments)
    and the sources' moments are reset.  Returns the number added (0 once ``cap`` is reached).
    """
    t = store.prefix(prefix)
    n_now = t["means"].shape[0]
    n_add = max(0, min(int(cap), int((1.0 + rate) * n_now)) - n_now)
    if n_add == 0:
        return 0
    op = torch.sigmoid(t["opacity_raw"]).cpu()
    if float(op.sum()) <= 0:
        raise TrainingError("stage B: every Gaussian has zero opacity; cannot grow the set")
    sources = _sample(op, n_add, generator)
    _split_sources(store, prefix, sources, min_opacity)
    src = sources.to(t["means"].device)
    store.append(prefix, {k: v[src].detach().clone() for k, v in store.prefix(prefix).items()})
    store.reset_moments(prefix, src)
    return n_add


def noise_gate(opacities: torch.Tensor, power: float = 100.0) -> torch.Tensor:
    """(1 − o)^power: ~1 for dead Gaussians, vanishing for opaque ones (METHOD.md §8.2, DBS)."""
    return torch.pow((1.0 - opacities).clamp_min(0.0), power)


@torch.no_grad()
def position_noise(means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor, opacities: torch.Tensor,
                   lr_xyz: float, *, noise_lr: float = 5e4, generator: torch.Generator | None = None
                   ) -> torch.Tensor:
    """The MCMC exploration noise Δx = Σ (z ⊙ g) · noise_lr · lr_xyz (not applied here).

    Args:
        means: (N,3) (only for device/dtype/count).  quats: (N,4) raw.  log_scales: (N,3).
        opacities: (N,) activated.  lr_xyz: the current position learning rate.
        noise_lr: 5e4 (3DGS-MCMC / DBS).  generator: CPU generator for z ~ N(0, I) (N,3).
    Returns:
        (N,3) with Σ = R diag(s²) Rᵀ the Gaussian's covariance (not its square root: 3DGS-MCMC
        multiplies by L Lᵀ) and g = (1 − o)^100 (:func:`noise_gate`).
    """
    n = means.shape[0]
    z = torch.randn((n, 3), generator=generator, dtype=torch.float32).to(means.device, means.dtype)
    R = quat_to_rotmat(quats.detach())
    s2 = torch.exp(2.0 * log_scales.detach())
    z = z * (noise_gate(opacities.detach()) * (noise_lr * lr_xyz))[:, None]
    # Σ z = R (s² ⊙ (Rᵀ z)), without forming the (N,3,3) covariance
    local = torch.einsum("nji,nj->ni", R, z) * s2
    return torch.einsum("nij,nj->ni", R, local)
