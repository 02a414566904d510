"""Abstract base classes of the swappable parts of estimation.

Shapes (one convention, checked at each boundary):
    features: (T, 6) ``[q1, q2, L1, L2, F1, F2]`` in the published data's units.
    pose: (T, 3) ``[x_mm, y_mm, theta_rad]``.
    action: (T, 2) actuator increments.
    glance: (3,) true pose of row 0, or ``None``.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.estimation.trajectory import Trajectory


class ObservationModel(abc.ABC):
    """Γ: a window of haptic features (and optionally the glance) → the object pose."""

    @abc.abstractmethod
    def fit(self, episodes: Sequence[Episode], *, seed: int = 0) -> ObservationModel:
        """Train on episodes that have a true pose; returns self."""

    @abc.abstractmethod
    def predict(self, features: np.ndarray, glance: np.ndarray | None = None) -> np.ndarray:
        """Causal per-step poses of one episode, batched.

        Args:
            features: (T, 6) the whole episode (row t uses rows ≤ t only).
            glance: (3,) pose of row 0 when the feature set uses the glance.

        Returns:
            (T, 3) ``[x_mm, y_mm, theta_rad]``.
        """

    @abc.abstractmethod
    def save(self, directory: Path) -> None:
        """Write weights and a JSON manifest to ``directory`` (no pickle)."""

    @property
    def needs_start(self) -> bool:
        """Whether prediction needs ``start``, the episode's first (6,) feature row.

        True for a Γ whose inputs are relative to that row (``--relative-angles``); callers then
        pass ``start=`` to the window predictions.
        """
        return False


class Critic(abc.ABC):
    """C: haptic features → the observation model's expected error, as a covariance R_t."""

    @abc.abstractmethod
    def covariance(self, features: np.ndarray, glance: np.ndarray | None = None) -> np.ndarray:
        """Measurement noise covariance per step.

        Args:
            features: (T, 6) one episode.
            glance: (3,) or ``None``.

        Returns:
            (T, 3, 3) R_t in [mm, mm, rad] units, calibrated so NEES ≈ 3 on validation data.
        """


class TransitionModel(abc.ABC):
    """f: x_{t+1} = x_t + f(x_{t-k..t}, a_t), in feature space, with an uncertainty."""

    @abc.abstractmethod
    def predict_delta(self, history: np.ndarray, action: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Predict the next feature change.

        Args:
            history: (N, k+1, 6) features x_{t-k..t}, oldest first.
            action: (N, 2) a_t.

        Returns:
            ``(mean, var)``: (N, 6) predicted x_{t+1} - x_t and its (N, 6) variance.
        """


class Estimator(abc.ABC):
    """Anything that turns an episode (features, actions, optional glance) into a `Trajectory`."""

    #: True when the estimate at t uses no row after t.
    causal: bool = True

    @abc.abstractmethod
    def estimate(self, episode: Episode, glance: np.ndarray | None = None) -> Trajectory:
        """Estimate the pose of every row of ``episode``."""


class Filter(Estimator):
    """An online estimator: one `step` per incoming sample."""

    @abc.abstractmethod
    def reset(self, glance: np.ndarray | None = None) -> None:
        """Start a new episode (with the initial glance as a prior when given)."""

    @abc.abstractmethod
    def step(self, features: np.ndarray, action: np.ndarray | None,
             time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Fuse one sample.

        Args:
            features: (6,) haptic features of this step.
            action: (2,) the action applied since the previous step (``None`` at the first).
            time_s: the sample's time (s), or ``None`` (one nominal step after the previous).

        Returns:
            ``(mean (3,), cov (3, 3))`` of the current pose.
        """


class OnlineCore(abc.ABC):
    """An online estimator's state machine on arrays (no learned models): `FusedFilter` feeds it."""

    @abc.abstractmethod
    def reset(self, glance: np.ndarray | None = None,
              glance_cov: np.ndarray | None = None) -> None:
        """Start an episode (glance (3,) as the first pose's prior when given).

        ``glance_cov`` (3, 3) is that prior's covariance (None: the fusion's glance covariance);
        the start prior (`hapticpose.estimation.start_prior`) is fused this way with its own.
        """

    @abc.abstractmethod
    def step(self, z: np.ndarray, R: np.ndarray, delta: np.ndarray | None,
             Q: np.ndarray | None, gap: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Fuse one step.

        Args:
            z: (3,) measurement [mm, mm, rad], non-finite to skip it.
            R: (3, 3) its covariance.
            delta: (3,) motion prior since the previous step (``None`` at the first).
            Q: (3, 3) its covariance (``None`` at the first).
            gap: nominal steps since the previous step.

        Returns:
            ``(mean (3,), cov (3, 3))`` of the pose.
        """


class Smoother(Estimator):
    """An offline estimator over a whole logged episode."""

    causal = False
