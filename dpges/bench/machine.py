"""What a benchmark row records about where it ran: the machine and the code revision.

Results of this project move between machines (kernel numerics differ per instruction set,
docs/METHOD.md §17), so every row of ``dpges bench quality`` carries these.
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

#: instruction-set flags worth recording (what -march=native may use)
_ISA = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "neon", "asimd")


def _cpuinfo() -> tuple[str, list[str]]:
    model, flags = platform.processor() or platform.machine(), []
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("model name", "Model", "Hardware") and value.strip():
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            have = set(value.split())
            flags = [f for f in _ISA if f in have]
    return model, flags


def machine_info(threads: int | None = None) -> dict:
    """CPU model, instruction-set flags, cores, the threads used, GPU (if torch sees one), OS."""
    import torch

    model, flags = _cpuinfo()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    from dpges.kernels._build import CXX_FLAGS

    build = "-march=native" if "-march=native" in CXX_FLAGS else "generic x86-64 (DPGES_NO_NATIVE=1)"
    return {"cpu": model, "isa": flags, "kernel_build": build, "cores": os.cpu_count(),
            "threads": threads or torch.get_num_threads(),
            "gpu": gpu, "os": f"{platform.system()} {platform.release()}", "python": platform.python_version(),
            "torch": torch.__version__}


def code_revision() -> dict:
    """The dpges version and, from a source checkout, the git commit (with ``dirty`` when the
    working tree has changes)."""
    import dpges

    rev = {"dpges": dpges.__version__, "git": None, "dirty": None}
    root = Path(dpges.__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return rev
    try:
        rev["git"] = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                    timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
        rev["dirty"] = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return rev
