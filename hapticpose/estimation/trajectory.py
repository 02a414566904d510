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
        modes: (T, K, 3) the modes' means of a multimodal estimator (θ wrapped), else None.
        mode_weights: (T, K) their probabilities (rows sum to 1), with ``modes``.
        mode_covs: (T, K, 3, 3) their covariances, with ``modes``.
    """

    mean: np.ndarray
    cov: np.ndarray
    ms_per_step: float = 0.0
    gated: np.ndarray | None = None
    modes: np.ndarray | None = None
    mode_weights: np.ndarray | None = None
    mode_covs: np.ndarray | None = None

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
        self._check_modes(mean.shape[0])

    def _check_modes(self, T: int) -> None:
        given = [x is not None for x in (self.modes, self.mode_weights, self.mode_covs)]
        if not any(given):
            return
        if not all(given):
            raise ValueError("Trajectory.modes, mode_weights and mode_covs come together")
        modes = np.asarray(self.modes, dtype=np.float64)
        if modes.ndim != 3 or modes.shape[0] != T or modes.shape[2] != 3:
            raise ValueError(f"Trajectory.modes must have shape ({T}, K, 3), got {modes.shape}")
        K = modes.shape[1]
        weights = np.asarray(self.mode_weights, dtype=np.float64)
        covs = np.asarray(self.mode_covs, dtype=np.float64)
        if weights.shape != (T, K) or covs.shape != (T, K, 3, 3):
            raise ValueError(f"Trajectory.mode_weights / mode_covs must have shapes ({T}, {K}) "
                             f"and ({T}, {K}, 3, 3), got {weights.shape} and {covs.shape}")
        object.__setattr__(self, "modes", modes)
        object.__setattr__(self, "mode_weights", weights)
        object.__setattr__(self, "mode_covs", covs)

    def __len__(self) -> int:
        return int(self.mean.shape[0])
