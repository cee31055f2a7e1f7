"""Headless/desktop OpenGL contexts, made safe to use next to torch.

Mesa's llvmpipe (the headless EGL driver on these machines) loads its own LLVM. torch's
``torch._dynamo`` (imported lazily, e.g. by the first ``torch.optim.Adam``) imports Triton,
whose ``libtriton.so`` bundles another LLVM; loading Triton *after* Mesa segfaults the process
(measured here: GL first then ``import triton`` crashes; the other order works).  So before
the first context is created we import ``torch._dynamo`` — which pulls in Triton — once.
"""

from __future__ import annotations

_prepared = False


def prepare_for_gl() -> None:
    """Load torch's Triton-using modules before Mesa's LLVM (see the module docstring)."""
    global _prepared
    if _prepared:
        return
    _prepared = True
    try:
        import torch._dynamo  # noqa: F401  (imports triton when installed)
    except Exception:  # torch without dynamo/triton: nothing to order
        pass


def create_headless_context(require: int = 330):
    """A standalone moderngl context through EGL (Mesa llvmpipe without a GPU)."""
    import moderngl

    prepare_for_gl()
    return moderngl.create_standalone_context(backend="egl", require=require)
