"""Training-loop names, kept importable from here: they live in `hapticpose.estimation.learned`."""

from hapticpose.estimation.learned.fitting import FitConfig, fit_network, seed_torch

__all__ = ["FitConfig", "fit_network", "seed_torch"]
