"""The built-in synthetic scene: ``dpges synth OUT_DIR``.

A procedural scene (textured ground, box and sphere with high-frequency textures, a glossy
sphere and torus with view-dependent highlights, thin wires, leaves, occlusions) rendered with
real OpenGL (moderngl, headless EGL) into a NeRF-Synthetic folder, with optional depth/normal
maps and a ``points3d.ply`` initial cloud sampled on the surfaces. Deterministic in the seed.
"""

from .config import SynthConfig, SynthError
from .generate import SynthScene, generate_scene, plan_scene, run_synth

__all__ = ["SynthConfig", "SynthError", "SynthScene", "generate_scene", "plan_scene", "run_synth"]
