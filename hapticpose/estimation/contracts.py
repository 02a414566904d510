"""What estimators and controllers need from a trained model set, as `typing.Protocol`s.

`hapticpose.estimation.models.ModelSet` satisfies both; a test double (a toy system, a model set
of another format) only has to provide these members. Shapes and units as in
`hapticpose.estimation.base`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from hapticpose.data.features import FeatureSet

if TYPE_CHECKING:
    import torch

    from hapticpose.estimation.base import Critic, TransitionModel
    from hapticpose.estimation.observation.base import WindowObservationModel


class EstimationModels(Protocol):
    """The estimators' view of a model set: batch and one-step measurements and motion."""

    feature_set: FeatureSet
    window: int
    history: int
    observation: WindowObservationModel
    calibration: dict[str, Any] | None
    envelope: dict[str, Any] | None

    def measure(self, features: np.ndarray, glance: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """(T, 6) → ``(z (T, 3), R (T, 3, 3))``, causal."""

    def motion(self, features: np.ndarray, action: np.ndarray,
               glance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(T, 6), (T, 2) → ``(delta (T−1, 3), Q (T−1, 3, 3))``."""

    def measure_window(self, window: np.ndarray, glance: np.ndarray | None = None,
                       start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(w, 6) → ``(z (3,), R (3, 3))``; ``start``: the episode's first (6,) row."""

    def motion_step(self, window_prev: np.ndarray, features_now: np.ndarray,
                    action: np.ndarray, glance: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(w, 6), (6,), (2,) → ``(delta (3,), Q (3, 3))``."""


class ControlModels(Protocol):
    """The controllers' view of a model set: batched torch functions for rollouts."""

    feature_set: FeatureSet
    window: int
    history: int
    observation: WindowObservationModel
    critic: Critic
    transition: TransitionModel

    def torch_transition(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, k+1, 6), (B, 2) → (B, 6) mean feature change."""

    def torch_transition_std(self, history: torch.Tensor, action: torch.Tensor
                             ) -> torch.Tensor:
        """(B, k+1, 6), (B, 2) → (B, 6) its standard deviation."""

    def torch_observe(self, window: torch.Tensor, glance: torch.Tensor | None = None,
                      start: torch.Tensor | None = None) -> torch.Tensor:
        """Γ: (B, w, 6) [+ (B, 3)] [+ (B, 6)] → (B, 3)."""

    def torch_critic_sigma(self, window: torch.Tensor, glance: torch.Tensor | None = None
                           ) -> torch.Tensor:
        """(B, w, 6) [+ (B, 3)] → (B, 3) per-axis σ (mm, mm, rad)."""
