"""Adaptive density control of 2DGS/3DGS (stage A, METHOD.md §8.1), on a :class:`ParamStore`.

The splats live in the store under one prefix (stage A uses ``"a"``) with the fields
``means`` (N,3), ``quats`` (N,4), ``log_scales`` (N,D) (D = 2 for 2D Gaussians, 3 for 3D),
``opacity_raw`` (N,) (a logit), ``sh_dc`` (N,1,3) and ``sh_rest`` (N,M,3).  The rules are the
2DGS/3DGS ones (facts from their papers and training scripts, code written here):

* **Statistics** (every iteration until ``densify_until``): for the visible splats,
  ``grad_accum += |g|`` with g the screen-space pseudo-gradient (N,2) in NDC units (what
  ``rasterize_2dgs``'s ``means2d_grad_sink`` receives), ``denom += 1``, and
  ``max_radii = max(max_radii, radius)`` (pixels).
* **Densify** (every ``interval`` iterations after ``densify_from``): mean gradient
  ḡ = grad_accum / denom (0 where denom = 0).  Candidates ḡ >= τ (τ = 2e-4).

  - *clone* a candidate whose largest scale is <= ``percent_dense`` · extent: an exact copy
    (every field) is appended;
  - *split* a larger candidate: it is replaced by 2 children at p + R (s ⊙ z),
    z ~ N(0, I) per axis (the normal axis of a 2D splat has s = 0, so the children stay in
    its plane), with scales s / (0.8 · 2) = s / 1.6 and the parent's rotation, opacity and
    colour.
  - ``cap``: when the candidates would push the count above ``cap`` (each clone or split adds
    one splat net), only the ``cap − N`` candidates with the largest ḡ are densified.
* **Prune** (right after densifying): opacity σ(o) < ``min_opacity`` (0.05); with
  ``prune_big`` (3DGS: after the first opacity-reset interval) also the splats whose largest
  scale exceeds 0.1 · extent, and, if ``max_screen_size`` is given, those whose ``max_radii``
  exceeds it.  Note: 2DGS/3DGS pass 20 px there, but their code zeroes ``max_radii2D`` while
  densifying, before the test, so the screen-size test never removes anything in the runs
  the papers report; stage A therefore passes ``None`` (the behaviour that ran).
* **Opacity reset**: o ← logit(min(σ(o), 0.01)) with the Adam moments of the opacity zeroed
  (and its pending gradient dropped, so that iteration's Adam step leaves it alone, as in 3DGS).

After a densify the statistics restart from zero for the new set of splats.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from dpges.kernels.projection import quat_to_rotmat

from .densify import TrainingError
from .optim import ParamStore

__all__ = ["DensifyStats", "densify_and_prune", "reset_opacity", "SPLIT_CHILDREN", "SPLIT_SCALE_DIV"]

SPLIT_CHILDREN = 2
"""Children per split splat (3DGS N = 2)."""
SPLIT_SCALE_DIV = 0.8 * SPLIT_CHILDREN
"""Children scales are the parent's divided by 0.8 · N = 1.6."""


@dataclass
class DensifyStats:
    """Screen-space statistics of N splats since the last densification."""

    grad_accum: Tensor
    """(N,) sum over visible iterations of the pseudo-gradient norm |g| (NDC units)."""
    denom: Tensor
    """(N,) number of iterations the splat was visible."""
    max_radii: Tensor
    """(N,) largest screen radius seen (pixels)."""

    @classmethod
    def zeros(cls, n: int, device: torch.device | str = "cpu") -> "DensifyStats":
        z = torch.zeros(n, dtype=torch.float32, device=device)
        return cls(z.clone(), z.clone(), z.clone())

    def __len__(self) -> int:
        return int(self.grad_accum.shape[0])

    @torch.no_grad()
    def add(self, grad2d: Tensor | None, visible: Tensor, radii: Tensor) -> None:
        """Accumulate one iteration.

        Args:
            grad2d: (N,2) ``means2d_grad_sink.grad`` (None = no gradient reached it: counts as 0).
            visible: (N,) bool, the splats in the view (``project_surfels(...).valid``).
            radii: (N,) or (N,2) screen half-extents in pixels (the max of the two is used).
        """
        n = len(self)
        if visible.shape != (n,):
            raise ValueError(f"densify stats hold {n} splats but visible has shape {tuple(visible.shape)}")
        r = radii.detach()
        if r.dim() == 2:
            r = r.max(dim=1).values
        r = r.to(self.max_radii)
        if grad2d is not None:
            g = grad2d.detach().to(self.grad_accum).norm(dim=-1)
            self.grad_accum += torch.where(visible, g, torch.zeros_like(g))
        self.denom += visible.to(self.denom.dtype)
        self.max_radii.copy_(torch.where(visible, torch.maximum(self.max_radii, r), self.max_radii))

    def mean_grad(self) -> Tensor:
        """(N,) ḡ = grad_accum / denom, 0 where the splat was never visible."""
        seen = self.denom > 0
        return torch.where(seen, self.grad_accum / torch.where(seen, self.denom, torch.ones_like(self.denom)),
                           torch.zeros_like(self.grad_accum))

    def state_dict(self) -> dict:
        return {"grad_accum": self.grad_accum.cpu(), "denom": self.denom.cpu(), "max_radii": self.max_radii.cpu()}

    @classmethod
    def from_state_dict(cls, sd: dict, device: torch.device | str = "cpu") -> "DensifyStats":
        return cls(sd["grad_accum"].to(device), sd["denom"].to(device), sd["max_radii"].to(device))


def _top_k_mask(mask: Tensor, score: Tensor, k: int) -> Tensor:
    """``mask`` restricted to its ``k`` entries with the largest ``score`` (ties: lower index)."""
    idx = torch.nonzero(mask).squeeze(1)
    if k <= 0:
        return torch.zeros_like(mask)
    if idx.numel() <= k:
        return mask
    order = torch.sort(score[idx], descending=True, stable=True).indices[:k]
    out = torch.zeros_like(mask)
    out[idx[order]] = True
    return out


@torch.no_grad()
def densify_and_prune(
    store: ParamStore,
    stats: DensifyStats,
    *,
    prefix: str = "a",
    grad_threshold: float = 2e-4,
    percent_dense: float = 0.01,
    extent: float,
    min_opacity: float = 0.05,
    prune_big: bool = False,
    big_world_ratio: float = 0.1,
    max_screen_size: float | None = None,
    cap: int | None = None,
    generator: torch.Generator | None = None,
) -> tuple[DensifyStats, dict[str, int]]:
    """Clone, split, then prune the splats of ``prefix`` (module doc); returns fresh zero
    statistics for the new set and the counts ``{"cloned", "split", "pruned", "n"}``.

    Raises:
        TrainingError: the pruning would remove every splat.
    """
    f = store.prefix(prefix)
    n = f["means"].shape[0]
    if len(stats) != n:
        raise ValueError(f"densify stats hold {len(stats)} splats but the store holds {n}")
    dev = f["means"].device
    grads = stats.mean_grad().to(dev)
    scales = torch.exp(f["log_scales"])
    max_scale = scales.max(dim=1).values
    small = max_scale <= percent_dense * extent
    cand = grads >= grad_threshold
    if cap is not None:
        cand = _top_k_mask(cand, grads, int(cap) - n)
    clone_sel = cand & small
    split_sel = cand & ~small
    n_clone, n_split = int(clone_sel.sum()), int(split_sel.sum())

    rows: dict[str, Tensor] = {}
    if n_clone or n_split:
        k = SPLIT_CHILDREN
        s = scales[split_sel].repeat(k, 1)  # (k*S, D), children of all parents, child-major (3DGS order)
        d = s.shape[1]
        # 2D splats: zero spread along the normal (the children stay in the splat's plane).
        std = torch.cat([s, s.new_zeros(s.shape[0], 3 - d)], 1) if d < 3 else s
        z = torch.randn(std.shape, generator=generator, dtype=torch.float32).to(std)
        R = quat_to_rotmat(f["quats"][split_sel]).repeat(k, 1, 1)
        for name, t in f.items():
            kids = t[split_sel].repeat((k,) + (1,) * (t.dim() - 1))
            if name == "means":
                kids = kids + (R @ (std * z)[..., None])[..., 0]
            elif name == "log_scales":
                kids = torch.log(s / SPLIT_SCALE_DIV)
            rows[name] = torch.cat([t[clone_sel], kids], 0)
        store.append(prefix, rows)

    # Prune: the split parents, then low-opacity (and, optionally, oversized) splats.
    f = store.prefix(prefix)
    n_new = f["means"].shape[0] - n
    remove = torch.cat([split_sel, split_sel.new_zeros(n_new)])
    low = torch.sigmoid(f["opacity_raw"]) < min_opacity
    prune = low
    if prune_big:
        prune = prune | (torch.exp(f["log_scales"]).max(dim=1).values > big_world_ratio * extent)
        if max_screen_size is not None:
            radii = torch.cat([stats.max_radii.to(dev), stats.max_radii.new_zeros(n_new).to(dev)])
            # Clones inherit their parent's screen radius; split children start at 0.
            if n_clone:
                radii[n:n + n_clone] = stats.max_radii.to(dev)[clone_sel]
            prune = prune | (radii > max_screen_size)
    prune = prune & ~remove
    keep = ~(remove | prune)
    if not bool(keep.any()):
        raise TrainingError(
            f"stage A pruning would remove all {int(keep.numel())} splats (opacity < {min_opacity} everywhere); "
            "check the cameras, the background colour and the initial points"
        )
    if not bool(keep.all()):
        store.keep(prefix, keep)
    n_final = int(keep.sum())
    counts = {"cloned": n_clone, "split": n_split, "pruned": int(prune.sum()), "n": n_final}
    return DensifyStats.zeros(n_final, stats.grad_accum.device), counts


@torch.no_grad()
def reset_opacity(store: ParamStore, prefix: str = "a", value: float = 0.01) -> None:
    """o ← logit(min(σ(o), value)); zero the opacity's Adam moments and drop its pending gradient."""
    t = store[f"{prefix}.opacity_raw"]
    op = torch.clamp(torch.sigmoid(t), max=value)
    t.copy_(torch.log(op / (1.0 - op)))
    t.grad = None
    if store.optimizer is not None:
        st = store.optimizer.state.get(t)
        if st:
            for key in ("exp_avg", "exp_avg_sq"):
                if key in st:
                    st[key].zero_()
