"""The `Controller` interface: goal reaching against a `Hand`, fed by an online estimator."""

from __future__ import annotations

import abc

import numpy as np


class Controller(abc.ABC):
    """Chooses the next actuator increment from the current belief and the goal.

    Shapes: ``goal_mm`` (2,) ``[x_mm, y_mm]``; ``mean`` (3,) and ``cov`` (3, 3) the estimator's
    pose belief; the returned action is (2,) and within the hand's bounds.
    """

    @abc.abstractmethod
    def reset(self, goal_mm: np.ndarray, glance: np.ndarray | None = None) -> None:
        """Start a new reach towards ``goal_mm`` (``glance``: (3,) initial pose for glance sets)."""

    @abc.abstractmethod
    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """The next (2,) action given the (6,) current features and the belief."""

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """Whether the controller believes the goal is reached (default: never)."""
        return False
