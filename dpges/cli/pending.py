"""Commands whose implementation is tracked in open issues.

They already have their final names and arguments so scripts and docs can be written
against them; running one says which issue delivers it and exits with status 2.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path


@dataclass
class ServeConfig:
    """Serve the WebGL2 viewer for a model on localhost."""

    model: Path
    """model.ply or a training output folder."""
    port: int = 8080
    """TCP port on 127.0.0.1."""
    _issue: int = 0


def run_pending(cfg) -> int:
    name = type(cfg).__name__.removesuffix("Config").lower()
    where = f"issue {cfg._issue}" if cfg._issue else "a later issue"
    print(f"dpges {name}: not implemented yet (tracked in {where}).", file=sys.stderr)
    return 2
