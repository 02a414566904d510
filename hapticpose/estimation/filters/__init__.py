"""Online filters: the particle filter (with its pure-function core) and the UKF baseline.

The classes are importable from here, loaded on first use (the backends import gtsam).
"""

from hapticpose.estimation.lazy import lazy_exports

__getattr__, __all__ = lazy_exports(__name__, {
    "hapticpose.estimation.filters.particle": ("ParticleFilter", "ParticleFilterConfig",
                                               "ParticleFilterCore"),
    "hapticpose.estimation.filters.ukf": ("UnscentedKalmanFilter", "UKFConfig", "UKFCore"),
})
