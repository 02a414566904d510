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

    def prepare(self, features: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Start the next `act` on these (6,) features before the belief is known (optional).

        A controller whose work mostly does not depend on the belief (the MPCs' rollouts) does
        it here, while the estimator updates elsewhere (`EstimatorProcess`); `act` with the same
        features then only scores. The default does nothing.
        """

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """Whether the controller believes the goal is reached (default: never)."""
        return False
