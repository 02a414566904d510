"""Smoothers: batch Levenberg–Marquardt over an episode and the online fixed-lag smoother.

The classes are importable from here, loaded on first use (the backends import gtsam).
"""

from hapticpose.estimation.lazy import lazy_exports

__getattr__, __all__ = lazy_exports(__name__, {
    "hapticpose.estimation.smoothers.batch": ("BatchSmoother", "BatchSmootherConfig",
                                              "SmoothFileConfig", "smooth_file"),
    "hapticpose.estimation.smoothers.fixed_lag": ("FixedLagSmoother", "FixedLagConfig",
                                                  "FixedLagCore"),
})
