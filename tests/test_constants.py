"""One source for the constants Python, C++ and GLSL share (dpges/kernels/constants.py): the
C++ copies agree with it, the GLSL gets it generated, and the defaults of every renderer use it."""

from __future__ import annotations

import dataclasses
import inspect
import re
from pathlib import Path

import pytest

from dpges.kernels import constants as C
from dpges.kernels.composite import RenderOptions
from dpges.kernels.projection import project_gaussians, project_surfels
from dpges.render.glsl import PROGRAMS, program_source
from dpges.scene.settings import RenderSettings

CSRC = Path(C.__file__).parent / "csrc"


def _cpp_constant(header: str, name: str) -> float:
    text = (CSRC / header).read_text()
    m = re.search(rf"constexpr double {name} = ([^;]+);", text)
    assert m, f"{name} not found in {header}"
    return float(eval(m.group(1), {}))  # literals like 1.0 / 255.0


@pytest.mark.parametrize("header,name,value", [
    ("dpges_common.h", "kMinAlpha", C.MIN_ALPHA),
    ("colour_math.h", "kSBBeta", C.SB_BETA),
])
def test_cpp_copies_agree(header, name, value):
    assert _cpp_constant(header, name) == pytest.approx(value, rel=1e-15)


def test_glsl_defines_are_generated_from_the_module():
    vs, fs = program_source("gaussian", "gl330", {"DP_NUM_LAYERS": 3, "DP_SH_VEC4": 1, "DP_SB_LOBES": 0,
                                                  "DP_NCOL": 3})
    for src in (vs, fs):
        defs = dict(re.findall(r"#define (DP_\w+) (\S+)", src))
        assert float(defs["DP_MIN_ALPHA"]) == C.MIN_ALPHA
        assert float(defs["DP_CUTOFF"]) == C.CUTOFF
        assert float(defs["DP_MIP_FILTER"]) == C.MIP_FILTER
        assert float(defs["DP_FRUSTUM_CLAMP"]) == C.FRUSTUM_CLAMP
        assert float(defs["DP_SH_C0"]) == C.SH_C0
        assert [float(defs[f"DP_SH_C3_{i}"]) for i in range(7)] == list(C.SH_C3)
    # no shader file writes one of the shared numbers itself
    for files in PROGRAMS.values():
        for name in set(files[0] + files[1]):
            text = (Path(program_source.__code__.co_filename).parent / "shaders" / name).read_text()
            for literal in ("0.00392", "3.4", "1.3", "0.2820947", "6.9314"):
                assert literal not in text, (name, literal)


def test_model_settings_override_the_generated_constants():
    vs, _ = program_source("gaussian", "es300", {"DP_NUM_LAYERS": 1, "DP_SH_VEC4": 1, "DP_SB_LOBES": 0,
                                                "DP_NCOL": 3}, {"DP_MIP_FILTER": 0.3})
    assert "#define DP_MIP_FILTER 0.3\n" in vs and vs.startswith("#version 300 es\n")


def test_python_defaults_use_the_module():
    opts = RenderOptions()
    assert (opts.num_layers, opts.w, opts.near, opts.surfel_cutoff, opts.gaussian_cutoff, opts.mip, opts.clamp) == (
        C.NUM_LAYERS, C.RIM_WEIGHT, C.NEAR, C.CUTOFF, C.CUTOFF, C.MIP_FILTER, C.FRUSTUM_CLAMP)
    s = RenderSettings()
    assert (s.num_layers, s.rim_weight, s.near, s.cutoff, s.mip, s.clamp) == (
        C.NUM_LAYERS, C.RIM_WEIGHT, C.NEAR, C.CUTOFF, C.MIP_FILTER, C.FRUSTUM_CLAMP)
    assert RenderSettings.ges().rim_weight == C.GES_RIM_WEIGHT
    sig = inspect.signature(project_gaussians).parameters
    assert (sig["near"].default, sig["mip"].default, sig["cutoff"].default, sig["clamp"].default) == (
        C.NEAR, C.MIP_FILTER, C.CUTOFF, C.FRUSTUM_CLAMP)
    assert inspect.signature(project_surfels).parameters["cutoff"].default == C.CUTOFF
    assert {f.name for f in dataclasses.fields(RenderSettings)} >= {"num_layers", "rim_weight", "near", "background"}
