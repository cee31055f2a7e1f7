"""Atomic checkpoints: a crashed or interrupted run resumes from the last one.

A checkpoint is one ``torch.save`` file written to ``<name>.tmp`` in the same folder and
renamed over the old file (``os.replace`` is atomic on POSIX), so a kill at any moment leaves
either the previous complete checkpoint or the new complete one — never a torn file.
"""

from __future__ import annotations

import io
from pathlib import Path

import torch

from dpges.atomic import atomic_write_bytes


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or belongs to a different configuration."""


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` (tensors, dicts, numbers; RNG states included by the caller) atomically.

    Serialised in memory first: torch's zip writer reports a full disk as an opaque
    RuntimeError, a plain write reports ENOSPC with the file name."""
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getbuffer())


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}; start the run without --resume")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # truncated or foreign file
        why = str(exc).split(". ")[0].strip() or type(exc).__name__
        raise CheckpointError(f"checkpoint {path} is unreadable ({why}); delete it to restart that stage from "
                              "its beginning, then resume") from exc


def rng_state() -> dict:
    import random

    import numpy as np

    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(st: dict) -> None:
    import random

    import numpy as np

    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])
