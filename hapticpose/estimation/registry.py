"""Names of the estimators the command line offers, and where each is implemented.

Entries are import paths (``module:Class``) so this file never has to change when a backend is
added or rewritten, and importing it costs nothing. Each class implements `Estimator` and has a
``from_models(models, *, seed=0, **options)`` classmethod.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hapticpose.estimation.base import Estimator
    from hapticpose.estimation.contracts import EstimationModels

ESTIMATORS: dict[str, str] = {
    "observation": "hapticpose.estimation.observation_only:ObservationOnly",
    "ukf": "hapticpose.estimation.filters.ukf:UnscentedKalmanFilter",
    "pf": "hapticpose.estimation.filters.particle:ParticleFilter",
    "pf-modes": "hapticpose.estimation.filters.particle_modes:HypothesisParticleFilter",
    "fixed-lag": "hapticpose.estimation.smoothers.fixed_lag:FixedLagSmoother",
    "smoother": "hapticpose.estimation.smoothers.batch:BatchSmoother",
}


def check_estimator_names(names: Iterable[str], error: type[Exception] = KeyError,
                          prefix: str = "") -> None:
    """Raise ``error`` naming the first of ``names`` that is not registered, and the valid ones.

    Args:
        names: estimator names to check.
        error: the exception type to raise (the caller's one-line error class).
        prefix: put before the message (e.g. the option that named it, ``"--estimators: "``).
    """
    for name in names:
        if name not in ESTIMATORS:
            raise error(f"{prefix}unknown estimator {name!r}; valid: {', '.join(ESTIMATORS)}")


def estimator_class(name: str) -> type:
    """The class registered under ``name``.

    Raises:
        KeyError: unknown name (the message lists the valid ones).
        ImportError: the backend is not built / not importable.
    """
    check_estimator_names([name])
    return getattr(importlib.import_module(estimator_module(name)),
                   ESTIMATORS[name].partition(":")[2])


def estimator_module(name: str) -> str:
    """The module that implements the registered estimator ``name`` (not imported)."""
    return ESTIMATORS[name].partition(":")[0]


def make_estimator(name: str, models: EstimationModels, *, seed: int = 0, **options: Any
                   ) -> Estimator:
    """Build the estimator ``name`` from a trained model set (a `Filter` when it is online)."""
    return estimator_class(name).from_models(models, seed=seed, **options)
