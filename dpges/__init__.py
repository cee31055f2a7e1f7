"""dpges — Depth Peeling for High-Fidelity Gaussian-Enhanced Surfel Rendering (DP-GES).

Layers (lower never imports higher; see docs/ARCHITECTURE.md):
``kernels`` (rasterizers) < ``scene`` (parameters, PLY) < ``data`` (cameras, datasets) <
``train`` < ``render`` < ``eval`` < ``cli``.
"""

import os as _os

# OpenMP threads of the compiled kernels (and torch) spin-wait by default; with 2 cores and any
# other load that cost 3.6x in CPU and wall time (measured).  Passive waiting unless the user
# chose otherwise; must be set before libgomp starts, i.e. before torch is imported.
_os.environ.setdefault("OMP_WAIT_POLICY", "passive")

# pycolmap ships its own zlib: if it is loaded before PIL's, later PNG writes abort the
# process ("free(): invalid pointer", measured here).  Loading PIL first avoids it.
import PIL.Image  # noqa: F401  E402

__version__ = "0.1.0"
