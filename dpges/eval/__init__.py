"""Evaluation: image metrics (PSNR, SSIM, LPIPS, FLIP) and LPIPS weight fetching.

Names are imported lazily so that ``import dpges.eval`` (or running
``python -m dpges.eval.lpips_weights``) does not pull in torch/lpips until needed.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "psnr": "dpges.eval.metrics",
    "ssim": "dpges.eval.metrics",
    "flip": "dpges.eval.metrics",
    "LPIPSMetric": "dpges.eval.metrics",
    "MetricInputError": "dpges.eval.metrics",
    "compute_metrics": "dpges.eval.metrics",
    "FetchWeightsConfig": "dpges.eval.lpips_weights",
    "WeightsUnavailable": "dpges.eval.lpips_weights",
    "fetch_weights": "dpges.eval.lpips_weights",
    "load_lpips": "dpges.eval.lpips_weights",
    "run_fetch_weights": "dpges.eval.lpips_weights",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'dpges.eval' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value
