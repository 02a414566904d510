"""Learned models (observation, critic, transition), estimators and metrics.

Imports `hapticpose.data` and `hapticpose.factors` only.
"""

from hapticpose.estimation.base import (
    Critic,
    Estimator,
    Filter,
    ObservationModel,
    OnlineCore,
    Smoother,
    TransitionModel,
)
from hapticpose.estimation.metrics import summarize_errors
from hapticpose.estimation.trajectory import Trajectory

__all__ = ["Critic", "Estimator", "Filter", "ObservationModel", "OnlineCore", "Smoother",
           "TransitionModel", "Trajectory", "summarize_errors"]
