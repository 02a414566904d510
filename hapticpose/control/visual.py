"""Vision baselines VS and MPC-Vis: the simulator's true pose stands in for the paper's camera.

These are the only controllers allowed to call `Hand.true_pose()`; they are upper references
for the haptic controllers, not estimators.
"""

from __future__ import annotations

import numpy as np

from hapticpose.control.haptic_servo import HapticServo, ServoConfig
from hapticpose.control.mpc import MPCConfig, RandomShootingMPC
from hapticpose.control.rollout import RolloutModel
from hapticpose.drivers.base import Hand
from hapticpose.errors import HapticposeError


def _true_pose(hand: Hand) -> np.ndarray:
    pose = hand.true_pose()
    if pose is None:
        raise HapticposeError(f"{type(hand).__name__} does not know the true pose: "
                              "VS / MPC-Vis need the simulator (or a tracked hand)")
    return np.asarray(pose, dtype=np.float64)


class VisualServo(HapticServo):
    """VS: the HS law on the true position."""

    def __init__(self, hand: Hand, cfg: ServoConfig, action_low: np.ndarray,
                 action_high: np.ndarray):
        super().__init__(cfg, action_low, action_high)
        self.hand = hand

    def position(self, mean: np.ndarray) -> np.ndarray:
        """(2,) the true position (the simulator stands in for the camera)."""
        return _true_pose(self.hand)[:2]


class VisualMPC(RandomShootingMPC):
    """MPC-Vis: random-shooting MPC whose predictions are anchored on the true pose.

    The learned feature-space transition model and Γ predict the change of position; the true
    pose replaces the estimator's mean (the paper used a camera-pose transition model instead).
    """

    def __init__(self, hand: Hand, model: RolloutModel, cfg: MPCConfig, action_low: np.ndarray,
                 action_high: np.ndarray):
        super().__init__(model, cfg, action_low, action_high)
        self.hand = hand

    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """See `Controller.act`."""
        return super().act(features, _true_pose(self.hand), cov)

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """See `Controller.done`."""
        return super().done(_true_pose(self.hand), cov)
