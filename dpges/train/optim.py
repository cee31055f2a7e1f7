"""Named, resizable parameters with their Adam state (the 3DGS ``cat``/``prune`` utilities).

Densification changes the number of primitives during training.  Every tensor of a primitive
set is one Adam parameter group, named ``"<set>.<field>"`` (e.g. ``"g.means"``,
``"s.log_scales"``), so rows can be appended (new primitives, zero moment estimates), removed
(pruning) or have their moments reset (MCMC relocation) without rebuilding the optimiser and
losing the state of the other rows.
"""

from __future__ import annotations

from typing import Iterable

import torch

from dpges.kernels._build import torch_on_kernel_threads


class ParamStore:
    """A dict of trainable tensors, one Adam group each.

    Args:
        params: ``name -> initial tensor`` (copied into new leaf tensors).
        lrs: ``name -> learning rate``; a name absent here is stored but not optimised
            (e.g. a surfel's depth margin ``eps``, which follows a schedule, not gradients).
        eps: Adam epsilon (1e-15 as 3DGS/GES).

    The step is torch's fused Adam (``fused=True``: one kernel per tensor instead of ~8 elementwise
    ops, 2-4x faster on CPU at these sizes; the same update rule, rounding differs from the
    unfused one by ~1e-7 relative).  Fused Adam keeps each ``step`` counter on its parameter's device.
    """

    def __init__(self, params: dict[str, torch.Tensor], lrs: dict[str, float], eps: float = 1e-15):
        self.tensors: dict[str, torch.Tensor] = {}
        groups = []
        for name, t in params.items():
            leaf = t.detach().clone().contiguous()
            if name in lrs:
                leaf.requires_grad_(True)
                groups.append({"params": [leaf], "lr": float(lrs[name]), "name": name})
            self.tensors[name] = leaf
        self.optimizer = torch.optim.Adam(groups, lr=0.0, eps=eps, fused=True) if groups else None

    # -- access -----------------------------------------------------------------------------
    def __getitem__(self, name: str) -> torch.Tensor:
        return self.tensors[name]

    def prefix(self, prefix: str) -> dict[str, torch.Tensor]:
        """``{field: tensor}`` for all names ``"<prefix>.<field>"``."""
        p = prefix + "."
        return {k[len(p):]: v for k, v in self.tensors.items() if k.startswith(p)}

    def _group(self, name: str):
        if self.optimizer is None:
            return None
        for g in self.optimizer.param_groups:
            if g["name"] == name:
                return g
        return None

    def set_lr(self, name: str, lr: float) -> None:
        g = self._group(name)
        if g is None:
            raise KeyError(f"{name} is not an optimised parameter")
        g["lr"] = float(lr)

    def get_lr(self, name: str) -> float:
        g = self._group(name)
        return 0.0 if g is None else float(g["lr"])

    def zero_grad(self) -> None:
        if self.optimizer is not None:
            self.optimizer.zero_grad(set_to_none=True)

    def step(self) -> None:
        if self.optimizer is not None:
            with torch_on_kernel_threads():  # one large elementwise pass: worth the second thread
                self.optimizer.step()

    # -- resizing ---------------------------------------------------------------------------
    def _replace(self, name: str, new: torch.Tensor, state_fn) -> None:
        old = self.tensors[name]
        g = self._group(name)
        new = new.detach().contiguous().requires_grad_(old.requires_grad)
        if g is not None:
            st = self.optimizer.state.pop(old, None)
            if st is not None:
                st = {k: (state_fn(v) if torch.is_tensor(v) and v.shape == old.shape else v) for k, v in st.items()}
                self.optimizer.state[new] = st
            g["params"][0] = new
        self.tensors[name] = new

    @torch.no_grad()
    def append(self, prefix: str, rows: dict[str, torch.Tensor]) -> None:
        """Append rows to every tensor of ``prefix`` (all fields must be given); moments start at 0."""
        fields = self.prefix(prefix)
        if set(rows) != set(fields):
            raise ValueError(f"append to {prefix!r} needs fields {sorted(fields)}, got {sorted(rows)}")
        for f, extra in rows.items():
            name = f"{prefix}.{f}"
            old = self.tensors[name]
            extra = extra.to(old)
            self._replace(name, torch.cat([old, extra], 0),
                          lambda v, n=extra.shape[0]: torch.cat([v, v.new_zeros((n,) + v.shape[1:])], 0))

    @torch.no_grad()
    def keep(self, prefix: str, mask: torch.Tensor) -> None:
        """Keep the rows of ``prefix`` where ``mask`` (bool (N,)) is true, with their moments."""
        for f in self.prefix(prefix):
            self._replace(f"{prefix}.{f}", self.tensors[f"{prefix}.{f}"][mask], lambda v: v[mask])

    @torch.no_grad()
    def reset_moments(self, prefix: str, idx: torch.Tensor) -> None:
        """Zero the Adam moments of rows ``idx`` (MCMC relocation)."""
        if self.optimizer is None:
            return
        for f in self.prefix(prefix):
            st = self.optimizer.state.get(self.tensors[f"{prefix}.{f}"])
            if not st:
                continue
            for k in ("exp_avg", "exp_avg_sq"):
                if k in st:
                    st[k][idx] = 0

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict:
        # clone: on CPU .cpu() is a no-op view, and an in-memory snapshot must not follow later steps
        out = {"tensors": {k: v.detach().cpu().clone() for k, v in self.tensors.items()}, "optimizer": None}
        if self.optimizer is not None:
            groups = []
            for g in self.optimizer.param_groups:
                p = g["params"][0]
                st = self.optimizer.state.get(p, {})
                groups.append({
                    "name": g["name"], "lr": g["lr"],
                    "state": {k: (v.detach().cpu().clone() if torch.is_tensor(v) else v) for k, v in st.items()},
                })
            out["optimizer"] = groups
        return out

    @classmethod
    def from_state_dict(cls, sd: dict, device: torch.device | str = "cpu", eps: float = 1e-15) -> "ParamStore":
        groups = sd["optimizer"] or []
        lrs = {g["name"]: g["lr"] for g in groups}
        store = cls({k: v.to(device) for k, v in sd["tensors"].items()}, lrs, eps=eps)
        for g in groups:
            p = store.tensors[g["name"]]
            if g["state"]:
                # every state tensor on the parameter's device, the 0-dim step counter included (fused)
                store.optimizer.state[p] = {k: (v.to(device) if torch.is_tensor(v) else v)
                                            for k, v in g["state"].items()}
        return store

    def names(self) -> Iterable[str]:
        return self.tensors.keys()
