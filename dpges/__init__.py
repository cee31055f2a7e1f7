"""dpges — Depth Peeling for High-Fidelity Gaussian-Enhanced Surfel Rendering (DP-GES).

Layers (lower never imports higher; see docs/ARCHITECTURE.md):
``kernels`` (rasterizers) < ``scene`` (parameters, PLY) < ``data`` (cameras, datasets) <
``train`` < ``render`` < ``eval`` < ``cli``.
"""

# pycolmap ships its own zlib: if it is loaded before PIL's, later PNG writes abort the
# process ("free(): invalid pointer", measured here).  Loading PIL first avoids it.
import PIL.Image  # noqa: F401  E402

__version__ = "0.1.0"
