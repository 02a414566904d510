"""Pure, vectorised particle-filter functions (no learned models, no state): the filter's core.

Shapes: ``particles`` (N, 3) poses [x_mm, y_mm, θ_rad]; ``bias`` (N, 3) per-particle bias means
(Rao-Blackwellised: the bias is linear-Gaussian given the pose path, and its covariance (3, 3) is
the same for every particle); ``log_weights`` (N,). Randomness always comes from a passed-in
`np.random.Generator`.
"""

from __future__ import annotations

import numpy as np

from hapticpose.data.episode import wrap_angle


def _check_particles(particles: np.ndarray) -> np.ndarray:
    particles = np.asarray(particles, dtype=np.float64)
    if particles.ndim != 2 or particles.shape[1] != 3:
        raise ValueError(f"particles must have shape (N, 3), got {particles.shape}")
    return particles


def sample_gaussian(mean: np.ndarray, cov: np.ndarray, n: int, rng: np.random.Generator
                    ) -> np.ndarray:
    """(n, 3) draws of N(mean, cov); ``mean`` (3,) or (n, 3), ``cov`` (3, 3)."""
    L = np.linalg.cholesky(_jittered(cov))
    return np.asarray(mean, dtype=np.float64) + rng.standard_normal((n, 3)) @ L.T


def _jittered(cov: np.ndarray) -> np.ndarray:
    cov = 0.5 * (np.asarray(cov, dtype=np.float64) + np.asarray(cov, dtype=np.float64).T)
    return cov + 1e-12 * max(1.0, float(np.trace(cov))) * np.eye(cov.shape[0])


def predict(particles: np.ndarray, delta: np.ndarray, Q: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:
    """Motion-prior proposal: s_i + Δ + w_i, w_i ~ N(0, Q), θ wrapped.

    Args:
        particles: (N, 3).
        delta: (3,) world-frame pose change.
        Q: (3, 3) its covariance.
        rng: random generator.

    Returns:
        (N, 3) new particles.
    """
    particles = _check_particles(particles)
    out = sample_gaussian(particles + np.asarray(delta, dtype=np.float64), Q,
                          particles.shape[0], rng)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def bias_predict(bias: np.ndarray, bias_cov: np.ndarray, phi: float, B: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """AR(1) bias prediction: means φ m_i, covariance φ² P + (1 − φ²) B."""
    return phi * bias, phi ** 2 * bias_cov + (1.0 - phi ** 2) * np.asarray(B)


def innovations(z: np.ndarray, particles: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """(N, 3) residuals z − s_i − m_i, θ wrapped."""
    r = np.asarray(z, dtype=np.float64) - particles - bias
    r[:, 2] = wrap_angle(r[:, 2])
    return r


def log_likelihood(residuals: np.ndarray, S: np.ndarray, nu: float | None) -> np.ndarray:
    """Log-density of residuals (N, 3) under N(0, S) (``nu`` None) or a Student-t with ``nu``
    degrees of freedom and scale S; constants shared by all particles are dropped."""
    S_inv = np.linalg.inv(_jittered(S))
    m2 = np.einsum("ni,ij,nj->n", residuals, S_inv, residuals)
    if nu is None:
        return -0.5 * m2
    return -0.5 * (nu + 3.0) * np.log1p(m2 / nu)


def mahalanobis2(residuals: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(N,) squared Mahalanobis distances of residuals under S."""
    return np.einsum("ni,ij,nj->n", residuals, np.linalg.inv(_jittered(S)), residuals)


def bias_update(bias: np.ndarray, bias_cov: np.ndarray, residuals: np.ndarray, W: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Kalman update of every particle's bias by its residual (measurement z = s + b + v, v ~ W).

    Returns:
        ``(bias (N, 3), bias_cov (3, 3))``.
    """
    S = bias_cov + W
    K = bias_cov @ np.linalg.inv(_jittered(S))
    cov = (np.eye(3) - K) @ bias_cov
    return bias + residuals @ K.T, 0.5 * (cov + cov.T)


def normalize_log_weights(log_weights: np.ndarray) -> np.ndarray:
    """Log-weights shifted so that they sum to one in linear space (log-sum-exp)."""
    m = np.max(log_weights)
    return log_weights - (m + np.log(np.sum(np.exp(log_weights - m))))


def effective_sample_size(log_weights: np.ndarray) -> float:
    """ESS = 1 / Σ w² of normalised weights."""
    w = np.exp(normalize_log_weights(log_weights))
    return float(1.0 / np.sum(w * w))


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling indices, the algorithm of `filterpy.monte_carlo.systematic_resample`.

    filterpy's version walks the cumulative sum in a Python loop (about 1 ms at 2,000 particles)
    and draws its offset from numpy's global generator; this one draws the single offset from
    ``rng`` and uses `np.searchsorted`, with identical output for the same offset (tested).

    Args:
        weights: (N,) normalised weights.
        rng: random generator.

    Returns:
        (N,) int indices.
    """
    n = weights.shape[0]
    positions = (rng.random() + np.arange(n)) / n
    return systematic_indices(weights, positions)


def systematic_indices(weights: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Indices for given sorted positions in [0, 1): first j with cumsum[j] > position."""
    cumulative = np.cumsum(weights)
    idx = np.searchsorted(cumulative, positions, side="right")
    return np.minimum(idx, weights.shape[0] - 1).astype(np.intp)


def roughen(particles: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Roughening after resampling (Gordon et al. 1993): jitter each axis by ``scale`` × the
    cloud's spread × N^(−1/3), so duplicated particles separate."""
    particles = _check_particles(particles)
    if scale <= 0:
        return particles
    n = particles.shape[0]
    spread = np.ptp(particles, axis=0)
    out = particles + rng.standard_normal(particles.shape) * (scale * spread * n ** (-1.0 / 3.0))
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def weighted_mean_cov(particles: np.ndarray, log_weights: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (circular for θ) and covariance (θ deviations wrapped about the mean).

    Returns:
        ``(mean (3,), cov (3, 3))``.
    """
    w = np.exp(normalize_log_weights(log_weights))
    mean = np.empty(3)
    mean[:2] = w @ particles[:, :2]
    mean[2] = np.arctan2(w @ np.sin(particles[:, 2]), w @ np.cos(particles[:, 2]))
    dev = particles - mean
    dev[:, 2] = wrap_angle(dev[:, 2])
    cov = (dev * w[:, None]).T @ dev
    return mean, 0.5 * (cov + cov.T)
