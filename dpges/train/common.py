"""Pieces every training stage shares: view sampling, learning-rate schedules, the JSON-lines
log and the progress bar."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch


class ViewSampler:
    """3DGS-style: draw training views from a shuffled stack, refilled when empty (no replacement
    within an epoch).  Deterministic from ``seed``; its state goes into checkpoints."""

    def __init__(self, n: int, seed: int = 0):
        if n <= 0:
            raise ValueError("the dataset has no training views")
        self.n = n
        self.rng = np.random.default_rng(seed)
        self.stack: list[int] = []

    def next(self) -> int:
        if not self.stack:
            self.stack = self.rng.permutation(self.n).tolist()
        return self.stack.pop()

    def state_dict(self) -> dict:
        return {"n": self.n, "stack": list(self.stack), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, st: dict) -> None:
        self.n = st["n"]
        self.stack = list(st["stack"])
        self.rng.bit_generator.state = st["rng"]


def exp_lr(step: int, lr_init: float, lr_final: float, max_steps: int, delay_steps: int = 0,
           delay_mult: float = 1.0) -> float:
    """3DGS ``get_expon_lr_func``: log-linear interpolation from lr_init to lr_final over max_steps."""
    if max_steps <= 0 or (lr_init == 0.0 and lr_final == 0.0):
        return lr_final
    if delay_steps > 0:
        delay = delay_mult + (1 - delay_mult) * math.sin(0.5 * math.pi * min(max(step / delay_steps, 0.0), 1.0))
    else:
        delay = 1.0
    t = min(max(step / max_steps, 0.0), 1.0)
    return delay * math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)


class RunLog:
    """Append-only JSON-lines log (``OUT/log.jsonl``): one object per line, flushed each write, so
    a killed run keeps everything up to its last line."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", buffering=1)

    def write(self, **record) -> None:
        record.setdefault("time", round(time.time(), 3))
        clean = {k: (float(v) if isinstance(v, (np.floating, torch.Tensor)) else v) for k, v in record.items()}
        self._f.write(json.dumps(clean) + "\n")

    def close(self) -> None:
        self._f.close()


class Progress:
    """A tqdm progress bar per stage showing iteration, loss, PSNR and primitive counts."""

    def __init__(self, stage: str, total: int, start: int = 0, enabled: bool | None = None):
        from tqdm import tqdm

        if enabled is None:
            enabled = True
        self.bar = tqdm(total=total, initial=start, desc=f"stage {stage}", unit="it", dynamic_ncols=True,
                        disable=not enabled, file=sys.stderr, smoothing=0.05)

    def update(self, n: int = 1, **fields) -> None:
        if fields:
            self.bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in fields.items()},
                                 refresh=False)
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()


def psnr_of(render: torch.Tensor, gt: torch.Tensor) -> float:
    mse = torch.mean((render.detach() - gt) ** 2).item()
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)
