"""The shader files compile as both dialects they are written for: desktop GL 3.3 core and
GLSL ES 3.00 (WebGL2), checked by Khronos' reference compiler (glslangValidator, Debian's
glslang-tools) for every program and the variants the renderer builds."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from dpges.render.glsl import PROGRAMS, program_source

VALIDATOR = shutil.which("glslangValidator")

# (layers K, SH vec4s per channel, SB lobes): SB with SH degree 0, SH degrees 0-1 / 2 / 3,
# SB over SH degree 2, every K
VARIANTS = [(1, 1, 0), (2, 1, 2), (3, 1, 2), (4, 4, 0), (3, 3, 0), (2, 3, 2), (4, 1, 4)]  # every MAX_LOBES layout


@pytest.mark.skipif(VALIDATOR is None, reason="glslangValidator not installed (apt-get install glslang-tools)")
@pytest.mark.parametrize("target", ["es300", "gl330"])
@pytest.mark.parametrize("program", sorted(PROGRAMS))
def test_programs_compile_for_both_targets(tmp_path, target, program):
    # the program-specific switches: every display mode, every set of blend targets
    extras = {"display": [{"DP_DISPLAY_MODE": m} for m in range(5)],
              "blend": [{"DP_BLEND_DT": a, "DP_BLEND_DT2": b} for a, b in ((0, 0), (1, 0), (1, 1))]}.get(program, [{}])
    for (k, nv, lobes), extra in [(v, e) for v in VARIANTS for e in extras]:
        vs, fs = program_source(program, target, {"DP_NUM_LAYERS": k, "DP_SH_VEC4": nv, "DP_SB_LOBES": lobes,
                                                  "DP_NCOL": 3 * nv + 2 * lobes, **extra})
        for src, stage in ((vs, "vert"), (fs, "frag")):
            tag = "_".join(str(v) for v in extra.values())
            path = tmp_path / f"{program}_{k}_{nv}_{lobes}_{tag}.{stage}"
            path.write_text(src)
            r = subprocess.run([VALIDATOR, str(path)], capture_output=True, text=True)
            assert r.returncode == 0, f"{target} {program} K={k} nv={nv} lobes={lobes} {stage}:\n{r.stdout}"


def test_unknown_target_is_refused():
    with pytest.raises(ValueError, match="es300"):
        program_source("peel", "gl460")


def test_every_supported_lobe_is_evaluated():
    """colour.glsl evaluates exactly pack.MAX_LOBES lobes per SH layout (no lobe dropped silently)."""
    import math

    from dpges.render.glsl import shader_file
    from dpges.scene.pack import MAX_LOBES

    src = shader_file("colour.glsl")
    for deg, lobes in MAX_LOBES.items():
        nv = math.ceil((deg + 1) ** 2 / 4)
        block = src.split(f"DP_SH_VEC4 == {nv}\n")[-1] if lobes else ""
        for k in range(lobes):
            assert f"DP_LOBE(a_c{3 * nv + 2 * k}, a_c{3 * nv + 2 * k + 1})" in block, (deg, k)
