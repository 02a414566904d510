"""Haptic servoing (HS): the paper's linear map from the position error to actuator increments.

a_t = [[1/Kx, 1/Ky], [-1/Kx, 1/Ky]] (p_g − p̂_t), Kx = Ky = 200 (after Calli & Dollar's visual
servoing), with p̂_t the online estimator's mean position; the result is clipped to the bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hapticpose.control.base import Controller


def servo_matrix(gain_x: float, gain_y: float) -> np.ndarray:
    """(2, 2) the paper's HS matrix [[1/Kx, 1/Ky], [-1/Kx, 1/Ky]] (action units per mm)."""
    return np.array([[1.0 / gain_x, 1.0 / gain_y], [-1.0 / gain_x, 1.0 / gain_y]])


def servo_action(goal_mm: np.ndarray, position_mm: np.ndarray, matrix: np.ndarray,
                 low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(2,) clipped M (p_g − p̂)."""
    err = np.asarray(goal_mm, dtype=np.float64) - np.asarray(position_mm, dtype=np.float64)[:2]
    return np.clip(matrix @ err, low, high)


@dataclass(frozen=True)
class ServoConfig:
    """HS settings: the paper's gains and the goal ε at which the reach ends."""

    gain_x: float = 200.0
    gain_y: float = 200.0
    goal_epsilon_mm: float = 2.0


class HapticServo(Controller):
    """HS driven by the estimator's mean.

    Args:
        cfg: gains and ε.
        action_low: (2,) bound.
        action_high: (2,) bound.
    """

    def __init__(self, cfg: ServoConfig, action_low: np.ndarray, action_high: np.ndarray):
        self.cfg = cfg
        self.matrix = servo_matrix(cfg.gain_x, cfg.gain_y)
        self.low = np.asarray(action_low, dtype=np.float64)
        self.high = np.asarray(action_high, dtype=np.float64)
        self.goal_mm = np.zeros(2)

    def reset(self, goal_mm: np.ndarray, glance: np.ndarray | None = None) -> None:
        self.goal_mm = np.asarray(goal_mm, dtype=np.float64).reshape(2)

    def position(self, mean: np.ndarray) -> np.ndarray:
        """(2,) the position the servo law uses (the belief mean; VS overrides with the truth)."""
        return np.asarray(mean, dtype=np.float64)[:2]

    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        return servo_action(self.goal_mm, self.position(mean), self.matrix, self.low, self.high)

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        return bool(np.hypot(*(self.position(mean) - self.goal_mm)) < self.cfg.goal_epsilon_mm)
