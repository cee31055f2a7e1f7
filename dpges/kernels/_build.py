"""Building and loading the compiled C++ kernels, and choosing a backend.

Every op in :mod:`dpges.kernels` has a pure-PyTorch reference and a compiled C++17/OpenMP
kernel.  The compiled kernels are built on first use with ``torch.utils.cpp_extension.load``
(JIT, ninja) and cached by torch under ``$TORCH_EXTENSIONS_DIR`` (default
``~/.cache/torch_extensions``), so only the first call in a fresh environment pays the
~5-10 s compile per kernel (they include only the ATen headers they need; docs/ARCHITECTURE.md,
"Kernel builds").  ``prebuild`` compiles the missing ones side by side (at most one
per core; ``dpges train`` starts it once its checks have passed, the test session at its start).
If compilation is impossible (no compiler, no ninja), ``backend="auto"``
falls back to the reference with one warning; ``backend="cpp"`` raises.

Backend selection (``resolve_backend``):

* ``"torch"`` — always the reference.
* ``"cpp"``   — the compiled kernel; error if unavailable or tensors are not on the CPU.
* ``"auto"``  — the compiled kernel for CPU tensors, the reference otherwise (CUDA tensors use
  the device-agnostic reference until CUDA launchers exist).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import sys
import threading
import warnings
from pathlib import Path

import torch

CSRC = Path(__file__).resolve().parent / "csrc"

#: Flags measured on these machines (measured on these 2-core machines; docs/ARCHITECTURE.md): -O3 -march=native plus the fast-math
#: subset that lets gcc vectorise expf via libmvec.  Full -ffast-math is avoided so NaN checks
#: keep working; inputs are validated in Python before the hot loop anyway.
CXX_FLAGS = [
    "-O3",
    "-std=c++20",  # torch 2.15 headers refuse -std=c++17; our code is C++17, the headers need 20
    "-fopenmp",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-ffp-contract=fast",
]
if os.environ.get("DPGES_NO_NATIVE", "0") != "1":
    CXX_FLAGS.append("-march=native")
LD_FLAGS = ["-fopenmp"]

_lock = threading.Lock()  # guards the dicts below; each extension builds under its own lock
_name_locks: dict[str, threading.Lock] = {}
_loaded: dict[str, object] = {}
_failed: dict[str, str] = {}

#: every compiled extension, (name, sources); the op modules name theirs from here
EXTENSIONS: dict[str, list[str]] = {
    "dpges_projection": ["projection.cpp"],
    "dpges_colour": ["colour.cpp"],
    "dpges_raster2dgs": ["raster2dgs.cpp"],
    "dpges_raster3dgs": ["raster3dgs.cpp"],
    "dpges_peel_splat": ["peel_splat.cpp"],
    "dpges_image_loss": ["image_loss.cpp"],
}


class KernelBuildError(RuntimeError):
    """The compiled kernel could not be built or loaded."""


def load_extension(name: str, sources: list[str], *, announce: bool = True):
    """Build (once) and load the C++ extension ``name`` from files in ``kernels/csrc``.

    Args:
        name: extension name, e.g. ``"dpges_peel_splat"``; it is also the namespace of its ops
            (``TORCH_LIBRARY(name, m)``), so one build of it per process.
        sources: file names relative to ``kernels/csrc``.
        announce: print a line when it has to compile (prebuild announces its builds itself).
    Returns:
        the extension's ops, ``torch.ops.<name>`` (``ext.forward(...)`` calls the op ``forward``).
    Raises:
        KernelBuildError: with the compiler's message if the build fails.
    """
    with _lock:
        lock = _name_locks.setdefault(name, threading.Lock())
    with lock:  # other extensions may build at the same time (see prebuild)
        if name in _loaded:
            return _loaded[name]
        if name in _failed:
            raise KernelBuildError(_failed[name])
        from torch.utils import cpp_extension

        paths = [str(CSRC / s) for s in sources]
        build_dir = _build_dir(name)
        if build_dir is not None:
            build_dir.mkdir(parents=True, exist_ok=True)
        if announce and not _is_built(name):
            print(
                f"dpges: compiling the C++ kernel '{name}' (first use only, ~10 s)...",
                file=sys.stderr,
                flush=True,
            )
        try:
            # A plain shared library that registers its ops with TORCH_LIBRARY(name, ...) when
            # loaded (csrc/dpges_torch.h says why not a pybind11 module: compile time).
            cpp_extension.load(
                name=name,
                sources=paths,
                extra_cflags=CXX_FLAGS,
                extra_ldflags=LD_FLAGS,
                extra_include_paths=[str(CSRC)],
                build_directory=str(build_dir) if build_dir else None,
                verbose=os.environ.get("DPGES_VERBOSE_BUILD", "0") == "1",
                is_python_module=False,
            )
            mod = _op_namespace(name)
        except Exception as exc:  # compiler missing, ninja missing, compile error
            msg = f"building C++ kernel '{name}' failed: {exc}"
            _failed[name] = msg
            raise KernelBuildError(msg) from exc
        with _lock:
            mod.set_threads(_kernel_threads or 0)
            _loaded[name] = mod
        return mod


def _op_namespace(name: str):
    """The loaded extension's ops, ``torch.ops.<name>`` (called like a module's functions), set to
    the current kernel thread count by the caller.  Every extension registers ``set_threads`` / ``num_threads``
    (csrc/dpges_torch.h); a library without them registered nothing under ``name``."""
    ns = getattr(torch.ops, name)
    if not hasattr(ns, "set_threads"):
        raise RuntimeError(f"the library registers no ops under torch.ops.{name} (TORCH_LIBRARY({name}, m) missing?)")
    return ns


#: threads the compiled kernels run on; None: torch's current count (see ``kernel_threads``)
_kernel_threads: int | None = None


@contextlib.contextmanager
def kernel_threads(n: int):
    """Within the block, torch's own ops run on one thread and the compiled kernels on ``n``.

    Why (``dpges bench train-profile``, lego, 2 cores): a training iteration runs hundreds of
    small torch ops (activations, losses, SSIM, Adam on 25k-row tensors).  With two threads each
    one wakes the second thread (``OMP_WAIT_POLICY=passive``) and together they got slower, not
    faster (stage A: 28 ms at two threads against 20 ms at one), while the kernels scale 1.8x.
    Splitting made stage A 16 %, B 7 % and C 24 % faster per iteration at 2 threads
    (benchmarks/results/train_profile_split_threads.json).  And as the kernels' results do not
    depend on their thread count, ``dpges train --threads N`` gives the same bits for every N
    (tests/test_train_e2e.py).

    The setting is process-wide (torch's thread count and every extension's, loaded now or later
    in the block): use it from one thread.  If the compiled kernels turn out unavailable inside
    the block (``resolve_backend`` falls back to the reference), torch gets ``n`` threads back."""
    before, before_k = torch.get_num_threads(), _kernel_threads
    _set_kernel_threads(max(1, int(n)))
    torch.set_num_threads(1)
    try:
        yield
    finally:
        _set_kernel_threads(before_k)
        torch.set_num_threads(before)


@contextlib.contextmanager
def torch_on_kernel_threads():
    """Inside :func:`kernel_threads`, let torch's own ops use the kernels' threads for a block of
    large elementwise work (the fused Adam step over every parameter: 0.70 -> 0.43 ms per
    iteration at 2 threads on lego's stage C, benchmarks/README.md); a no-op outside it.  Torch's
    elementwise kernels split the elements between threads, so the bits do not change."""
    n = _kernel_threads
    before = torch.get_num_threads()
    if n is None or n <= before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _set_kernel_threads(n: int | None) -> None:
    global _kernel_threads
    with _lock:  # with load_extension's registration: an extension loading meanwhile gets n too
        _kernel_threads = n
        for ns in _loaded.values():
            ns.set_threads(n or 0)


def _build_dir(name: str) -> Path | None:
    """``$DPGES_BUILD_DIR/<name>``, or None for torch's own extension cache."""
    if os.environ.get("DPGES_BUILD_DIR"):
        return Path(os.environ["DPGES_BUILD_DIR"]) / name
    return None


def _is_built(name: str) -> bool:
    """Whether a built library of ``name`` exists (it may still be rebuilt if sources changed)."""
    if name in _loaded:
        return True
    folder = _build_dir(name)
    if folder is None:
        from torch.utils import cpp_extension

        folder = Path(cpp_extension._get_build_directory(name, verbose=False))
    return (folder / f"{name}.so").exists()


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


# One queue and worker pool for every prebuild() call of the process, so a second call never
# runs more compiles than there are cores nor queues a name twice.
_queue: list[str] = []
_queued: set[str] = set()
_workers: list[threading.Thread] = []
_stop = threading.Event()


def _worker() -> None:
    while not _stop.is_set():
        with _lock:
            if not _queue:
                return
            name = _queue.pop(0)
        try:
            load_extension(name, EXTENSIONS[name], announce=False)
        except KernelBuildError:
            pass  # recorded in _failed; the op that needs it reports it


@atexit.register
def _finish_builds() -> None:
    """At exit: start no further build, but let the ones under way finish.  A build cut off
    mid-compile leaves its compiler running as an orphan in the build folder, and with torch
    < 2.16 a lock file there on which every later process would wait forever."""
    _stop.set()
    for t in list(_workers):
        t.join()


def prebuild(names: list[str] | None = None, *, wait: bool = False) -> list[threading.Thread]:
    """Compile the missing extensions among ``names`` (default: all) side by side.

    Each extension is one translation unit, so building them one after another on first use
    leaves all cores but one idle for minutes; here up to one build per core runs at a time
    (threads; ninja runs the compiler as a subprocess, so they overlap).  With ``wait=False``
    the builds run in the background while the caller goes on; the first use of an extension
    waits for its build, and at exit the builds under way finish (no new one starts).  A
    failed build is recorded and reported at first use, exactly as without prebuilding.
    Prints one line naming what it compiles.  Returns the worker threads it started.
    """
    if os.environ.get("DPGES_BACKEND") == "torch":
        return []
    with _lock:
        todo = [n for n in (names if names is not None else list(EXTENSIONS))
                if n not in _queued and n not in _failed and n not in _loaded]
    todo = [n for n in todo if not _is_built(n)]
    if len(todo) < 2:
        return []  # nothing to overlap: the first use builds it as before
    with _lock:
        _queue.extend(todo)
        _queued.update(todo)
        alive = sum(t.is_alive() for t in _workers)
        started = [threading.Thread(target=_worker, name=f"dpges-build-{len(_workers) + i}", daemon=True)
                   for i in range(max(0, min(len(todo), _cores() - alive)))]
        _workers.extend(started)
    print(f"dpges: compiling {len(todo)} C++ kernels side by side (first use only, ~20-40 s): {', '.join(todo)}",
          file=sys.stderr, flush=True)
    for t in started:
        t.start()
    if wait:
        for t in list(_workers):
            t.join()
    return started


_warned: set[str] = set()


def resolve_backend(backend: str, *tensors: torch.Tensor, ext: tuple[str, list[str]] | None = None):
    """Decide which implementation runs.

    Args:
        backend: ``"auto"``, ``"cpp"`` or ``"torch"``.
        tensors: the op's input tensors (their device decides ``auto``).
        ext: ``(name, sources)`` of the compiled extension for this op.
    Returns:
        ``(kind, ops)``: ``("cpp", torch.ops.<extension>)`` or ``("torch", None)``.
    """
    if backend not in ("auto", "cpp", "torch"):
        raise ValueError(f"backend must be 'auto', 'cpp' or 'torch', got {backend!r}")
    if backend == "torch" or ext is None:
        if backend == "cpp":
            raise KernelBuildError("this op has no compiled kernel")
        return "torch", None
    on_cpu = all(t.device.type == "cpu" for t in tensors if isinstance(t, torch.Tensor))
    if backend == "auto" and not on_cpu:
        return "torch", None
    if backend == "cpp" and not on_cpu:
        raise KernelBuildError("the compiled kernels run on CPU tensors only; use backend='torch' or 'auto'")
    if os.environ.get("DPGES_BACKEND") == "torch" and backend == "auto":
        return "torch", None
    try:
        return "cpp", load_extension(*ext)
    except KernelBuildError as exc:
        if backend == "cpp":
            raise
        if _kernel_threads is not None:  # the reference does the kernels' work: give torch the threads
            torch.set_num_threads(_kernel_threads)
        if ext[0] not in _warned:
            _warned.add(ext[0])
            warnings.warn(f"{exc}; falling back to the PyTorch reference (slow)", RuntimeWarning, stacklevel=3)
        return "torch", None
