"""Online filters: the particle filter (with its pure-function core) and the UKF baseline.

The classes are importable from here, loaded on first use (the backends import gtsam).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ParticleFilter": "hapticpose.estimation.filters.particle",
    "ParticleFilterConfig": "hapticpose.estimation.filters.particle",
    "ParticleFilterCore": "hapticpose.estimation.filters.particle",
    "UnscentedKalmanFilter": "hapticpose.estimation.filters.ukf",
    "UKFConfig": "hapticpose.estimation.filters.ukf",
    "UKFCore": "hapticpose.estimation.filters.ukf",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
