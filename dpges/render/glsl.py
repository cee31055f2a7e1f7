"""Assemble the GLSL programs from the shader files (``dpges/render/shaders``), for desktop GL
3.3 core or WebGL2 (GLSL ES 3.00).

The shader files are written once in the subset both dialects accept. A program's source is::

    <version / precision header of the target>
    <#define lines: the shared constants (dpges.kernels.constants), then the program's own>
    <the program's files, concatenated in order>

The browser viewer assembles the same files in the same order (there is no ``#include`` in
GLSL); :data:`PROGRAMS` is the list both follow.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from dpges.kernels.constants import glsl_defines

__all__ = ["SHADER_DIR", "HEADERS", "PROGRAMS", "program_source", "shader_file"]

SHADER_DIR = Path(__file__).resolve().parent / "shaders"

HEADERS = {
    "gl330": "#version 330 core\n",
    "es300": "#version 300 es\nprecision highp float;\nprecision highp int;\nprecision highp sampler2D;\n",
}
"""First lines of every source, per target."""

PROGRAMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "peel": (("common.glsl", "camera.glsl", "colour.glsl", "surfel.vert"), ("common.glsl", "peel.frag")),
    "blend": (("fullscreen.vert",), ("common.glsl", "blend.frag")),
    "gaussian": (("common.glsl", "camera.glsl", "colour.glsl", "gaussian.vert"), ("common.glsl", "gaussian.frag")),
    "display": (("fullscreen.vert",), ("common.glsl", "display.frag")),
}
"""Program -> (vertex stage files, fragment stage files)."""


@lru_cache(maxsize=None)
def shader_file(name: str) -> str:
    return (SHADER_DIR / name).read_text()


def program_source(program: str, target: str = "gl330", defines: dict[str, object] | None = None,
                   constants: dict[str, float] | None = None) -> tuple[str, str]:
    """(vertex source, fragment source) of ``program`` for ``target`` ("gl330" or "es300").

    defines: the program's own ``#define`` values (DP_NUM_LAYERS, DP_SH_VEC4, ...).
    constants: overrides of shared constants a model records (e.g. ``{"DP_MIP_FILTER": 0.1}``).
    """
    if target not in HEADERS:
        raise ValueError(f"unknown GLSL target {target!r}; expected one of {sorted(HEADERS)}")
    shared = glsl_defines()
    if constants:
        lines = []
        for line in shared.splitlines():
            key = line.split()[1]
            lines.append(f"#define {key} {float(constants[key])!r}" if key in constants else line)
        shared = "\n".join(lines) + "\n"
    own = "".join(f"#define {k} {v}\n" for k, v in (defines or {}).items())
    vs_files, fs_files = PROGRAMS[program]
    head = HEADERS[target] + shared + own
    return (head + "".join(shader_file(f) for f in vs_files), head + "".join(shader_file(f) for f in fs_files))
