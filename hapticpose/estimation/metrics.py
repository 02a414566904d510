"""Accuracy and consistency metrics of pose estimates (defined in docs/formats.md)."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from hapticpose.data.episode import wrap_angle

#: 95% quantile of χ² with 3 degrees of freedom.
CHI2_95_3DOF = float(chi2.ppf(0.95, 3))


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Error ``estimate - truth`` with θ wrapped.

    Args:
        estimate: (N, 3) ``[x_mm, y_mm, theta_rad]``.
        truth: (N, 3) same layout.

    Returns:
        (N, 3) error.
    """
    estimate = np.asarray(estimate, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if estimate.shape != truth.shape or estimate.ndim != 2 or estimate.shape[1] != 3:
        raise ValueError(f"estimate and truth must both be (N, 3), got {estimate.shape} "
                         f"and {truth.shape}")
    err = estimate - truth
    err[:, 2] = wrap_angle(err[:, 2])
    return err


def position_rmse_mm(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Root mean square of the Euclidean position error, mm."""
    err = pose_error(estimate, truth)
    return float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))))


def position_rmse_per_axis_mm(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Per-axis position RMSE (Euclidean / √2), the figure the paper's tables appear to report."""
    return position_rmse_mm(estimate, truth) / np.sqrt(2.0)


def orientation_rmse_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    """RMSE of the wrapped orientation error, degrees."""
    err = pose_error(estimate, truth)
    return float(np.degrees(np.sqrt(np.mean(err[:, 2] ** 2))))


def nees(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared per row.

    Args:
        estimate: (N, 3).
        cov: (N, 3, 3) covariance of the estimate.
        truth: (N, 3).

    Returns:
        (N,) eᵀ Σ⁻¹ e; a consistent estimator averages 3.
    """
    err = pose_error(estimate, truth)
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (err.shape[0], 3, 3):
        raise ValueError(f"cov must have shape ({err.shape[0]}, 3, 3), got {cov.shape}")
    sol = np.linalg.solve(cov, err[:, :, None])[:, :, 0]
    return np.einsum("ni,ni->n", err, sol)


def coverage95(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of rows whose true pose lies in the estimate's 95% region (χ², 3 dof)."""
    return float(np.mean(nees(estimate, cov, truth) <= CHI2_95_3DOF))


def summarize_errors(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray,
                     ms_per_step: float = 0.0) -> dict[str, float]:
    """All metrics of docs/formats.md in one dict (the ``evaluate`` JSON's per-estimator entry)."""
    n = nees(estimate, cov, truth)
    return {
        "position_rmse_mm": position_rmse_mm(estimate, truth),
        "position_rmse_per_axis_mm": position_rmse_per_axis_mm(estimate, truth),
        "orientation_rmse_deg": orientation_rmse_deg(estimate, truth),
        "nees": float(np.mean(n)),
        "coverage95": float(np.mean(n <= CHI2_95_3DOF)),
        "ms_per_step": float(ms_per_step),
    }
