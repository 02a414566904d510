"""`Trajectory`: what every estimator returns — a pose mean and covariance per step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """Per-step pose estimates of one episode.

    Attributes:
        mean: (T, 3) ``[x_mm, y_mm, theta_rad]``, θ wrapped to [-π, π).
        cov: (T, 3, 3) covariance in [mm, mm, rad] units, symmetric positive definite.
        ms_per_step: wall time per step of the estimator that made it (0 if not measured).
        gated: (T,) bool, rows whose sample the estimator treated as missing (a glitch, a value
            outside the training envelope); all False when nothing was gated.
    """

    mean: np.ndarray
    cov: np.ndarray
    ms_per_step: float = 0.0
    gated: np.ndarray | None = None

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean, dtype=np.float64)
        cov = np.asarray(self.cov, dtype=np.float64)
        if mean.ndim != 2 or mean.shape[1] != 3:
            raise ValueError(f"Trajectory.mean must have shape (T, 3), got {mean.shape}")
        if cov.shape != (mean.shape[0], 3, 3):
            raise ValueError(f"Trajectory.cov must have shape ({mean.shape[0]}, 3, 3), "
                             f"got {cov.shape}")
        gated = (np.zeros(mean.shape[0], dtype=bool) if self.gated is None
                 else np.asarray(self.gated, dtype=bool))
        if gated.shape != (mean.shape[0],):
            raise ValueError(f"Trajectory.gated must have shape ({mean.shape[0]},), "
                             f"got {gated.shape}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "gated", gated)

    def __len__(self) -> int:
        return int(self.mean.shape[0])
