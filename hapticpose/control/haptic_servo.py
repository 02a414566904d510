"""Haptic servoing (HS): the paper's linear map from the position error to actuator increments.

a_t = [[1/Kx, 1/Ky], [-1/Kx, 1/Ky]] (p_g − p̂_t), Kx = Ky = 200 (after Calli & Dollar's visual
servoing), with p̂_t the online estimator's mean position; the result is clipped to the bounds.

The signs of that matrix belong to the paper's hand frame (the differential action moves the
object along x, the common action along y). Frames differ between rigs — in the simulator's frame
y grows away from the palm and closing both tendons pulls the object towards it, so the paper's
y column would drive the object away from the goal. `servo_signs` therefore reads the two signs
from logged data (least squares Δp ≈ J a over the workspace episodes) and keeps the paper's
magnitudes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hapticpose.control.base import Controller


def servo_matrix(gain_x: float, gain_y: float, sign_x: float = 1.0, sign_y: float = 1.0
                 ) -> np.ndarray:
    """(2, 2) the paper's HS matrix [[sx/Kx, sy/Ky], [-sx/Kx, sy/Ky]] (action units per mm)."""
    return np.array([[sign_x / gain_x, sign_y / gain_y], [-sign_x / gain_x, sign_y / gain_y]])


def servo_signs(episodes) -> tuple[float, float]:  # noqa: ANN001
    """Signs (s_x, s_y) of the HS matrix for a hand frame, from logged episodes.

    Fits Δp_t ≈ J a_t (least squares over every step of ``episodes``, which need pose and action)
    and returns the signs of J's differential-x and common-y responses, ``J[0,0] − J[0,1]`` and
    ``J[1,0] + J[1,1]`` (both +1 in the paper's frame).
    """
    dp, acts = [], []
    for ep in episodes:
        if ep.pose is None or len(ep.time) < 2:
            continue
        dp.append(np.diff(ep.pose[:, :2], axis=0))
        acts.append(ep.action[:-1])
    if not dp:
        return 1.0, 1.0
    jt, *_ = np.linalg.lstsq(np.concatenate(acts), np.concatenate(dp), rcond=None)
    j = jt.T
    return float(np.sign(j[0, 0] - j[0, 1]) or 1.0), float(np.sign(j[1, 0] + j[1, 1]) or 1.0)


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
    sign_x: float = 1.0
    sign_y: float = 1.0


class HapticServo(Controller):
    """HS driven by the estimator's mean.

    Args:
        cfg: gains and ε.
        action_low: (2,) bound.
        action_high: (2,) bound.
    """

    def __init__(self, cfg: ServoConfig, action_low: np.ndarray, action_high: np.ndarray):
        self.cfg = cfg
        self.matrix = servo_matrix(cfg.gain_x, cfg.gain_y, cfg.sign_x, cfg.sign_y)
        self.low = np.asarray(action_low, dtype=np.float64)
        self.high = np.asarray(action_high, dtype=np.float64)
        self.goal_mm = np.zeros(2)

    def reset(self, goal_mm: np.ndarray, glance: np.ndarray | None = None) -> None:
        """See `Controller.reset`."""
        self.goal_mm = np.asarray(goal_mm, dtype=np.float64).reshape(2)

    def position(self, mean: np.ndarray) -> np.ndarray:
        """(2,) the position the servo law uses (the belief mean; VS overrides with the truth)."""
        return np.asarray(mean, dtype=np.float64)[:2]

    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """See `Controller.act`."""
        return servo_action(self.goal_mm, self.position(mean), self.matrix, self.low, self.high)

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """See `Controller.done`."""
        return bool(np.hypot(*(self.position(mean) - self.goal_mm)) < self.cfg.goal_epsilon_mm)
