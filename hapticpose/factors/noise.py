"""GTSAM noise models from covariance arrays: per-step Gaussian covariances and robust kernels."""

from __future__ import annotations

import gtsam
import numpy as np

#: Robust kernels by name (``none`` keeps the plain Gaussian).
ROBUST_KERNELS: tuple[str, ...] = ("none", "huber", "cauchy")

#: Smallest eigenvalue allowed in a covariance handed to GTSAM (its whitening needs a Cholesky).
_MIN_EIGENVALUE = 1e-12


def symmetric_pd(cov: np.ndarray) -> np.ndarray:
    """Covariances made exactly symmetric, with tiny eigenvalues lifted (one batched call).

    Args:
        cov: (..., d, d) symmetric positive (semi-)definite covariances.

    Returns:
        (..., d, d) symmetric covariances whose eigenvalues are at least 1e-12 · max(1, λ_max),
        so GTSAM's Cholesky never fails on a critic output that rounds to singular.

    Raises:
        ValueError: a matrix is not square or has a non-finite entry.
    """
    cov = np.asarray(cov, dtype=np.float64)
    if cov.ndim < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"covariance must be square, got shape {cov.shape}")
    if not np.isfinite(cov).all():
        raise ValueError("covariance has a non-finite entry")
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    w, v = np.linalg.eigh(cov)
    floor = _MIN_EIGENVALUE * np.maximum(1.0, w[..., -1])
    low = w[..., 0] < floor
    if low.any():
        lifted = np.maximum(w, floor[..., None])
        fixed = (v * lifted[..., None, :]) @ np.swapaxes(v, -1, -2)
        cov = np.where(low[..., None, None], fixed, cov)
    return cov


def gaussian(cov: np.ndarray, *, conditioned: bool = False) -> gtsam.noiseModel.Base:
    """A full-covariance Gaussian noise model.

    Args:
        cov: (d, d) symmetric positive (semi-)definite covariance; tiny eigenvalues are lifted so
            GTSAM's Cholesky never fails on a critic output that rounds to singular.
        conditioned: ``cov`` already came out of `symmetric_pd` (skips the check).
    """
    cov = np.asarray(cov, dtype=np.float64)
    if cov.ndim != 2:
        raise ValueError(f"covariance must be one (d, d) matrix, got shape {cov.shape}")
    return gtsam.noiseModel.Gaussian.Covariance(cov if conditioned else symmetric_pd(cov))


def robust(base: gtsam.noiseModel.Base, kernel: str, threshold: float) -> gtsam.noiseModel.Base:
    """Wrap ``base`` in a robust M-estimator.

    Args:
        base: the Gaussian noise model.
        kernel: one of `ROBUST_KERNELS`.
        threshold: the kernel's parameter in whitened units (σ), e.g. 1.345 for Huber at 95%
            efficiency, 2.385 for Cauchy.
    """
    if kernel == "none":
        return base
    if threshold <= 0:
        raise ValueError(f"robust kernel threshold must be > 0, got {threshold}")
    if kernel == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(threshold)
    elif kernel == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(threshold)
    else:
        raise ValueError(f"unknown robust kernel {kernel!r}; valid: {', '.join(ROBUST_KERNELS)}")
    return gtsam.noiseModel.Robust.Create(est, base)
