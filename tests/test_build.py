"""Building the compiled kernels: one table of extensions, side-by-side prebuilds."""

from __future__ import annotations

import threading
import time

import pytest

from dpges.kernels import _build


def _join_running_builds():
    for t in threading.enumerate():
        if t.name.startswith("dpges-build-"):
            t.join()


def test_extension_table_is_what_the_ops_load():
    from dpges.kernels import _colour_cpp, _image_loss_cpp, _projection_cpp, peel, raster2dgs, raster3dgs

    used = [_colour_cpp.EXT, _projection_cpp.EXT, peel.EXT, raster2dgs._EXT, raster3dgs._EXT, _image_loss_cpp.EXT]
    assert sorted((n, tuple(s)) for n, s in used) == sorted((n, tuple(s)) for n, s in _build.EXTENSIONS.items())
    assert all((_build.CSRC / s).is_file() for srcs in _build.EXTENSIONS.values() for s in srcs)


class _FakeOps(str):
    """Stands for torch.ops.<name>: records the kernel thread counts it is given."""

    def set_threads(self, n):
        self.__dict__.setdefault("threads", []).append(n)


@pytest.fixture
def fake_builds(monkeypatch):
    """cpp_extension.load replaced by a 0.2 s sleep that records how many run at once."""
    from torch.utils import cpp_extension

    _join_running_builds()  # the session's real prebuild must not meet the fake
    state = {"active": 0, "peak": 0, "calls": [], "fail": set()}
    lock = threading.Lock()

    def load(name, **_):
        with lock:
            state["active"] += 1
            state["peak"] = max(state["peak"], state["active"])
            state["calls"].append(name)
        time.sleep(0.2)
        with lock:
            state["active"] -= 1
        if name in state["fail"]:
            raise RuntimeError("c++: error: boom")
        return None

    names = ["fake_a", "fake_b", "fake_c"]
    monkeypatch.setattr(cpp_extension, "load", load)
    monkeypatch.setattr(_build, "_op_namespace", lambda name: _FakeOps(f"module {name}"))
    monkeypatch.setattr(_build, "EXTENSIONS", {n: ["projection.cpp"] for n in names})
    monkeypatch.setattr(_build, "_loaded", {})
    monkeypatch.setattr(_build, "_failed", {})
    monkeypatch.setattr(_build, "_is_built", lambda n: n in _build._loaded)
    monkeypatch.setattr(_build, "_cores", lambda: 2)
    for name, value in (("_queue", []), ("_queued", set()), ("_workers", [])):
        monkeypatch.setattr(_build, name, value)
    monkeypatch.delenv("DPGES_BACKEND", raising=False)
    return state, names


def test_prebuild_runs_one_build_per_core_side_by_side(fake_builds, capfd):
    state, names = fake_builds
    threads = _build.prebuild(names)
    assert len(threads) == 2  # one per core, not one per extension
    assert _build.prebuild(names) == []  # queued already: a second call starts nothing more
    for t in threads:
        t.join()
    assert sorted(state["calls"]) == names  # each built once
    assert state["peak"] == 2  # two at a time (one after another would peak at 1, unbounded at 3)
    assert capfd.readouterr().err.count("\n") == 1  # one line, not one per kernel
    assert _build.load_extension("fake_c", ["projection.cpp"]) == "module fake_c"
    assert len(state["calls"]) == 3  # first use after the prebuild compiles nothing


def test_first_use_during_a_prebuild_waits_instead_of_building_twice(fake_builds):
    state, names = fake_builds
    threads = _build.prebuild(names)
    assert _build.load_extension("fake_a", ["projection.cpp"]) == "module fake_a"
    for t in threads:
        t.join()
    assert sorted(state["calls"]) == names


def test_exit_lets_running_builds_finish_and_starts_no_more(fake_builds, monkeypatch):
    state, names = fake_builds
    monkeypatch.setattr(_build, "_cores", lambda: 1)
    monkeypatch.setattr(_build, "_stop", threading.Event())
    _build.prebuild(names)
    time.sleep(0.05)  # the one worker is inside its first build
    _build._finish_builds()  # what atexit runs
    assert state["calls"] == ["fake_a"] and "fake_a" in _build._loaded  # finished, the rest not started


def test_a_failed_prebuild_is_reported_at_first_use(fake_builds):
    state, names = fake_builds
    state["fail"].add("fake_b")
    _build.prebuild(names, wait=True)
    assert _build.load_extension("fake_a", ["projection.cpp"]) == "module fake_a"
    with pytest.raises(_build.KernelBuildError, match="fake_b.*boom"):
        _build.load_extension("fake_b", ["projection.cpp"])
    assert state["calls"].count("fake_b") == 1  # not retried on every use


def test_extensions_include_only_the_aten_headers():
    """Every extension registers its ops with TORCH_LIBRARY under its own name (the name
    load_extension looks up in torch.ops) and includes csrc/dpges_torch.h, never
    <torch/extension.h> (18 s of header parsing per kernel; docs/ARCHITECTURE.md)."""
    import re

    for name, sources in _build.EXTENSIONS.items():
        text = "".join((_build.CSRC / s).read_text() for s in sources)
        assert "torch/extension.h" not in text and "PYBIND11_MODULE" not in text, name
        assert '#include "dpges_torch.h"' in text, name
        assert re.findall(r"TORCH_LIBRARY\((\w+),", text) == [name], name


def test_kernel_threads_reach_extensions_loaded_before_and_inside(fake_builds):
    """kernel_threads(n) gives torch one thread and every extension n: those already loaded and
    one first loaded inside the block; both get 0 (torch's count) again after it."""
    import torch

    before = torch.get_num_threads()
    a = _build.load_extension("fake_a", ["projection.cpp"])
    with _build.kernel_threads(3):
        assert torch.get_num_threads() == 1
        b = _build.load_extension("fake_b", ["projection.cpp"])
    assert torch.get_num_threads() == before
    assert a.threads == [0, 3, 0] and b.threads == [3, 0]
