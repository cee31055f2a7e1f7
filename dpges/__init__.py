"""dpges — Depth Peeling for High-Fidelity Gaussian-Enhanced Surfel Rendering (DP-GES).

Layers (lower never imports higher; see docs/ARCHITECTURE.md):
``kernels`` (rasterizers) < ``scene`` (parameters, PLY) < ``data`` (cameras, datasets) <
``train`` < ``render`` < ``eval`` < ``cli``.
"""

__version__ = "0.1.0"
