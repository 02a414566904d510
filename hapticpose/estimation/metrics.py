"""Accuracy and consistency metrics of pose estimates (defined in docs/formats.md)."""

from __future__ import annotations

import numpy as np
from scipy.special import chdtri  # scipy.special, not scipy.stats: seconds less to import

from hapticpose.data.episode import wrap_angle

#: 95% quantile of χ² with 3 degrees of freedom.
CHI2_95_3DOF = float(chdtri(3, 0.05))
#: 95% quantiles of χ² with 2 (position) and 1 (orientation) degrees of freedom.
CHI2_95_2DOF = float(chdtri(2, 0.05))
CHI2_95_1DOF = float(chdtri(1, 0.05))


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


def position_coverage95(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of rows whose true position lies in the estimate's 95% position region (2 dof)."""
    err = pose_error(estimate, truth)[:, :2]
    cov = np.asarray(cov, dtype=np.float64)[:, :2, :2]
    m2 = np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[:, :, None])[:, :, 0])
    return float(np.mean(m2 <= CHI2_95_2DOF))


def orientation_coverage95(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of rows whose true θ lies in the estimate's 95% interval (1 dof, wrapped)."""
    err = pose_error(estimate, truth)[:, 2]
    var = np.asarray(cov, dtype=np.float64)[:, 2, 2]
    return float(np.mean(err ** 2 / var <= CHI2_95_1DOF))


def mean_log_likelihood(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float:
    """Mean Gaussian log-density of the true pose under the estimate (θ error wrapped).

    Units: log of a density in mm⁻² rad⁻¹ (comparable between estimators on the same rows).
    """
    return float(np.mean(_gaussian_log_density(pose_error(estimate, truth), cov)))


def _gaussian_log_density(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(n,) log N(err; 0, cov) of (n, 3) errors under (n, 3, 3) covariances."""
    cov = np.asarray(cov, dtype=np.float64)
    _, logdet = np.linalg.slogdet(cov)
    m2 = np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[:, :, None])[:, :, 0])
    return -0.5 * (m2 + logdet + 3.0 * np.log(2.0 * np.pi))


def mixture_log_likelihood(modes: np.ndarray, mode_weights: np.ndarray, mode_covs: np.ndarray,
                           truth: np.ndarray) -> float:
    """Mean log-density of the true pose under a Gaussian mixture belief (θ errors wrapped).

    Args:
        modes: (N, K, 3) the modes' means.
        mode_weights: (N, K) their probabilities.
        mode_covs: (N, K, 3, 3) their covariances.
        truth: (N, 3) true poses.

    Units as `mean_log_likelihood`, so the two compare on the same rows.
    """
    modes = np.asarray(modes, dtype=np.float64)
    N, K, _ = modes.shape
    err = modes - np.asarray(truth, dtype=np.float64)[:, None, :]
    err[..., 2] = wrap_angle(err[..., 2])
    log_comp = _gaussian_log_density(
        err.reshape(N * K, 3),
        np.asarray(mode_covs, dtype=np.float64).reshape(N * K, 3, 3)).reshape(N, K)
    with np.errstate(divide="ignore"):
        log_w = np.log(np.asarray(mode_weights, dtype=np.float64))
    return float(np.mean(np.logaddexp.reduce(log_comp + log_w, axis=1)))


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of the (n,) values ``x``, tied values sharing their mean rank (float64)."""
    x = np.asarray(x)
    order = np.argsort(x, kind="stable")
    sorted_x = x[order]
    # a run of equal values starts where the sorted value changes
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], x.size]
    mean_rank = (starts + ends + 1) / 2.0          # mean of the ranks starts+1 .. ends
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = np.repeat(mean_rank, ends - starts)
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two (n,) arrays: Pearson's of their average ranks.

    The same statistic as ``scipy.stats.spearmanr`` without importing ``scipy.stats`` (seconds
    of every command's start-up). 0 when either array is constant.
    """
    ra, rb = average_ranks(a), average_ranks(b)
    ra -= ra.mean()
    rb -= rb.mean()
    denom = np.sqrt(np.dot(ra, ra) * np.dot(rb, rb))
    return float(np.dot(ra, rb) / denom) if denom > 0 else 0.0


def sigma_error_ranking(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray
                        ) -> tuple[float, float]:
    """How well the position σ ranks the position error.

    Returns:
        ``(spearman, ratio)``: Spearman rank correlation between σ_p = √(tr Σ_pos) and the
        Euclidean position error, and the position RMSE of the highest-σ fifth of rows over
        that of the lowest-σ fifth (1: σ says nothing).
    """
    err = np.linalg.norm(pose_error(estimate, truth)[:, :2], axis=1)
    sigma = np.sqrt(np.trace(np.asarray(cov, dtype=np.float64)[:, :2, :2], axis1=1, axis2=2))
    if err.size < 10 or np.ptp(sigma) == 0:
        return 0.0, 1.0
    rho = spearman(sigma, err)
    order = np.argsort(sigma, kind="stable")
    k = max(err.size // 5, 1)
    low = np.sqrt(np.mean(err[order[:k]] ** 2))
    high = np.sqrt(np.mean(err[order[-k:]] ** 2))
    return rho, float(high / low) if low > 0 else float("inf")


def summarize_errors(estimate: np.ndarray, cov: np.ndarray, truth: np.ndarray,
                     ms_per_step: float = 0.0) -> dict[str, float]:
    """All metrics of docs/formats.md in one dict (the ``evaluate`` JSON's per-estimator entry)."""
    n = nees(estimate, cov, truth)
    rank = sigma_error_ranking(estimate, cov, truth)
    return {
        "position_rmse_mm": position_rmse_mm(estimate, truth),
        "position_rmse_per_axis_mm": position_rmse_per_axis_mm(estimate, truth),
        "orientation_rmse_deg": orientation_rmse_deg(estimate, truth),
        "nees": float(np.mean(n)),
        "coverage95": float(np.mean(n <= CHI2_95_3DOF)),
        "coverage95_position": position_coverage95(estimate, cov, truth),
        "coverage95_orientation": orientation_coverage95(estimate, cov, truth),
        "loglik": mean_log_likelihood(estimate, cov, truth),
        "sigma_spearman": rank[0],
        "sigma_ratio_top_bottom_fifth": rank[1],
        "ms_per_step": float(ms_per_step),
    }
