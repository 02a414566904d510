"""Smoothers: batch Levenberg–Marquardt over an episode and the online fixed-lag smoother.

The classes are importable from here, loaded on first use (the backends import gtsam).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "BatchSmoother": "hapticpose.estimation.smoothers.batch",
    "BatchSmootherConfig": "hapticpose.estimation.smoothers.batch",
    "SmoothFileConfig": "hapticpose.estimation.smoothers.batch",
    "smooth_file": "hapticpose.estimation.smoothers.batch",
    "FixedLagSmoother": "hapticpose.estimation.smoothers.fixed_lag",
    "FixedLagConfig": "hapticpose.estimation.smoothers.fixed_lag",
    "FixedLagCore": "hapticpose.estimation.smoothers.fixed_lag",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
