"""Pure, vectorised particle-filter functions (no learned models, no state): the filter's core.

Shapes: ``particles`` (N, 3) poses [x_mm, y_mm, θ_rad]; ``bias`` (N, 3) per-particle bias means
(Rao-Blackwellised: the bias is linear-Gaussian given the pose path, and its covariance (3, 3) is
the same for every particle); ``log_weights`` (N,). Randomness always comes from a passed-in
`np.random.Generator`.

Memory layout: every function accepts any (N, 3) array, and the (N, 3) arrays it makes are
column-major (Fortran order), as the particle filter keeps its particles and biases. With three
columns a row-major array makes numpy run its inner loops over 3 values, so elementwise ops and
row-times-matrix products (`rows_times`) are faster column-major. The numbers do not depend on the
layout.
"""

from __future__ import annotations

import math

import numpy as np

from hapticpose.data.episode import wrap_angle

_TWO_PI = 2.0 * np.pi


def wrap_fast(angle_rad: np.ndarray) -> np.ndarray:
    """Angles wrapped to [−π, π] by rounding.

    Faster than the modulo of `wrap_angle` on particle arrays; ±π may stay ±π, which every use
    here treats alike.
    """
    angle_rad = np.asarray(angle_rad, dtype=np.float64)
    return angle_rad - _TWO_PI * np.rint(angle_rad * (1.0 / _TWO_PI))


def _wrap_in_place(angle_rad: np.ndarray) -> None:
    """`wrap_fast` written into a float64 array or column view: same numbers, one temporary."""
    turns = angle_rad * (1.0 / _TWO_PI)
    np.rint(turns, out=turns)
    turns *= _TWO_PI
    angle_rad -= turns


def rows_times(x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``x @ A.T`` for (N, k) rows and a (m, k) matrix → (N, m), column-major.

    Computed as ``(A @ x.T).T``: numpy gives bit-identical numbers either way (tested), and this
    form is the fast one for a column-major result (see the module docstring).
    """
    return (A @ x.T).T


def _check_particles(particles: np.ndarray) -> np.ndarray:
    particles = np.asarray(particles, dtype=np.float64)
    if particles.ndim != 2 or particles.shape[1] != 3:
        raise ValueError(f"particles must have shape (N, 3), got {particles.shape}")
    return particles


def sample_gaussian(mean: np.ndarray, cov: np.ndarray, n: int, rng: np.random.Generator
                    ) -> np.ndarray:
    """(n, 3) draws of N(mean, cov); ``mean`` (3,) or (n, 3), ``cov`` (3, 3)."""
    L = cholesky(_jittered(cov))
    return np.asarray(mean, dtype=np.float64) + rows_times(rng.standard_normal((n, 3)), L)


def _jittered(cov: np.ndarray) -> np.ndarray:
    """(cov + covᵀ) / 2 + 1e-12 · max(1, tr) · I: symmetric and safely positive definite."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape == (3, 3):
        (a, b, c), (d, e, f), (g, h, i) = cov.tolist()
        a, e, i = 0.5 * (a + a), 0.5 * (e + e), 0.5 * (i + i)
        b, c, f = 0.5 * (b + d), 0.5 * (c + g), 0.5 * (f + h)
        jitter = 1e-12 * max(1.0, a + e + i)
        return np.array([[a + jitter, b, c], [b, e + jitter, f], [c, f, i + jitter]])
    cov = 0.5 * (cov + cov.T)
    return cov + 1e-12 * max(1.0, float(np.trace(cov))) * np.eye(cov.shape[0])


# 3 × 3 linear algebra on Python floats. np.linalg's per-call machinery, not the arithmetic, is
# the cost at 3 × 3, and a filter step needs two Cholesky factors and three inverses. Same
# formulas as LAPACK's unblocked routines, so the factors agree with np.linalg's to rounding
# (tested); other sizes use np.linalg.
def cholesky(A: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor L (L Lᵀ = A) of a symmetric positive-definite (n, n) A.

    Reads the lower triangle, like `np.linalg.cholesky`, and like it raises
    `np.linalg.LinAlgError` when A is not positive definite (or not finite).
    """
    A = np.asarray(A, dtype=np.float64)
    if A.shape != (3, 3):
        return np.linalg.cholesky(A)
    (a00, _, _), (a10, a11, _), (a20, a21, a22) = A.tolist()
    if not a00 > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l00 = math.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    d1 = a11 - l10 * l10
    if not d1 > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l11 = math.sqrt(d1)
    l21 = (a21 - l20 * l10) / l11
    d2 = a22 - (l20 * l20 + l21 * l21)
    if not d2 > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    return np.array([[l00, 0.0, 0.0], [l10, l11, 0.0], [l20, l21, math.sqrt(d2)]])


def inv_lower(L: np.ndarray) -> np.ndarray:
    """Inverse of a lower-triangular (n, n) L with a non-zero diagonal."""
    L = np.asarray(L, dtype=np.float64)
    if L.shape != (3, 3):
        return np.linalg.inv(L)
    (l00, _, _), (l10, l11, _), (l20, l21, l22) = L.tolist()
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    i10 = -(l10 * i00) * i11
    i21 = -(l21 * i11) * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    return np.array([[i00, 0.0, 0.0], [i10, i11, 0.0], [i20, i21, i22]])


def inv_spd(A: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite (n, n) A (through its Cholesky factor at 3 × 3)."""
    A = np.asarray(A, dtype=np.float64)
    if A.shape != (3, 3):
        return np.linalg.inv(A)
    L_inv = inv_lower(cholesky(A))
    return L_inv.T @ L_inv


def predict(particles: np.ndarray, delta: np.ndarray, Q: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:
    """Motion-prior proposal: s_i + Δ + w_i, w_i ~ N(0, Q).

    Particle θ is left on its branch (not wrapped): every function here wraps θ differences
    itself, so wrapping each particle every step would only cost time.

    Args:
        particles: (N, 3).
        delta: (3,) world-frame pose change.
        Q: (3, 3) its covariance.
        rng: random generator.

    Returns:
        (N, 3) new particles.
    """
    particles = _check_particles(particles)
    return sample_gaussian(particles + np.asarray(delta, dtype=np.float64), Q,
                           particles.shape[0], rng)


def optimal_proposal(particles: np.ndarray, delta: np.ndarray, Q: np.ndarray, z: np.ndarray,
                     bias: np.ndarray, S: np.ndarray, rng: np.random.Generator,
                     gate_m2: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Locally optimal proposal for z = s + m_i + e, e ~ N(0, S), motion prior N(s_i + Δ, Q).

    Each particle moves to a draw of p(s_t | s_{t−1,i}, z_t) = N(μ_i, Σ), Σ = (Q⁻¹ + S⁻¹)⁻¹,
    μ_i = ŝ_i + K r_i with ŝ_i = s_i + Δ, r_i = z − ŝ_i − m_i (θ wrapped), K = Q (Q + S)⁻¹; its
    weight grows by the predictive likelihood of r_i under Q + S (returned as the squared
    Mahalanobis distance). Particles whose r_i is beyond ``gate_m2`` (an implausible, probably
    outlying measurement) keep the plain motion-prior draw, so one bad measurement cannot drag
    the cloud; the heavy-tailed weight then decides.

    Args:
        particles: (N, 3) previous poses.
        delta: (3,) motion prior.
        Q: (3, 3) its covariance.
        z: (3,) measurement.
        bias: (N, 3) predicted bias means.
        S: (3, 3) predicted bias covariance + white measurement covariance.
        rng: random generator.
        gate_m2: squared Mahalanobis gate for using the measurement in the proposal.

    Returns:
        ``(particles (N, 3), m2 (N,))``: new particles and the predictive squared Mahalanobis
        distances of their residuals under Q + S.
    """
    particles = _check_particles(particles)
    predicted = particles + np.asarray(delta, dtype=np.float64)
    r = innovations(z, predicted, bias)
    Q = _jittered(Q)
    total = _jittered(Q + S)
    L_inv = inv_lower(cholesky(total))
    white = rows_times(r, L_inv)
    m2 = np.einsum("ij,ij->i", white, white)
    K = Q @ (L_inv.T @ L_inv)  # Q (Q + S)⁻¹ from the factor already at hand
    Sigma = Q - K @ Q
    noise = rng.standard_normal(particles.shape)
    L_post = cholesky(_jittered(Sigma))
    if m2.max() <= gate_m2:  # the usual case (no particle gated): one affine map for all
        return predicted + rows_times(r, K) + rows_times(noise, L_post), m2
    use = m2 <= gate_m2
    L_prior = cholesky(Q)
    mean = predicted + np.where(use[:, None], rows_times(r, K), 0.0)
    out = mean + np.where(use[:, None], rows_times(noise, L_post), rows_times(noise, L_prior))
    return out, m2


def bias_predict(bias: np.ndarray, bias_cov: np.ndarray, phi: np.ndarray, B: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Bias prediction with Φ = diag(phi (d,)): means Φ β_i, covariance Φ P Φ + B − Φ B Φ.

    B (d, d) is the stationary covariance of the new step; φ = 1 keeps a block constant.
    """
    phi = np.asarray(phi, dtype=np.float64)
    outer = phi[:, None] * phi[None, :]
    return bias * phi, outer * bias_cov + (1.0 - outer) * np.asarray(B)


def innovations(z: np.ndarray, particles: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """(N, 3) residuals z − s_i − m_i, θ wrapped."""
    r = np.asarray(z, dtype=np.float64) - particles - bias
    _wrap_in_place(r[:, 2])
    return r


def log_likelihood(residuals: np.ndarray, S: np.ndarray, nu: float | None) -> np.ndarray:
    """Log-density of residuals (N, 3) under N(0, S), or Student-t (``nu`` dof, scale S).

    ``nu`` None gives the Gaussian; constants shared by all particles are dropped.
    """
    return log_likelihood_m2(mahalanobis2(residuals, S), nu)


def log_likelihood_m2(m2: np.ndarray, nu: float | None) -> np.ndarray:
    """`log_likelihood` from precomputed squared Mahalanobis distances (N,)."""
    if nu is None:
        return -0.5 * m2
    return -0.5 * (nu + 3.0) * np.log1p(m2 / nu)


def mahalanobis2(residuals: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(N,) squared Mahalanobis distances of residuals under S (via its Cholesky factor)."""
    L_inv = inv_lower(cholesky(_jittered(S)))
    white = rows_times(residuals, L_inv)
    return np.einsum("ij,ij->i", white, white)


def bias_update(bias: np.ndarray, bias_cov: np.ndarray, residuals: np.ndarray, W: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Kalman update of every particle's bias state by its residual.

    The bias state stacks k blocks of 3 (k = 1: the AR(1) bias; k = 2: the episode-constant
    bias and the AR(1) bias); the measurement sees their sum, z = s + H β + v, H = [I … I],
    v ~ N(0, W).

    Args:
        bias: (N, 3k) per-particle means β_i.
        bias_cov: (3k, 3k) their shared covariance.
        residuals: (N, 3) z − s_i − H β_i.
        W: (3, 3) white measurement covariance.

    Returns:
        ``(bias (N, 3k), bias_cov (3k, 3k))``.
    """
    if bias.shape[1] == 3:  # H = I: skip the block products (this runs every step)
        K = bias_cov @ inv_spd(_jittered(bias_cov + W))
        cov = bias_cov - K @ bias_cov
        return bias + rows_times(residuals, K), 0.5 * (cov + cov.T)
    H = measurement_matrix(bias.shape[1])
    S = H @ bias_cov @ H.T + W
    K = bias_cov @ H.T @ inv_spd(_jittered(S))
    cov = (np.eye(bias.shape[1]) - K @ H) @ bias_cov
    return bias + rows_times(residuals, K), 0.5 * (cov + cov.T)


def measurement_matrix(bias_dim: int) -> np.ndarray:
    """(3, bias_dim) H = [I … I]: the measured bias is the sum of the 3-blocks."""
    if bias_dim % 3:
        raise ValueError(f"bias state dimension must be a multiple of 3, got {bias_dim}")
    return np.tile(np.eye(3), (1, bias_dim // 3))


def measured_bias(bias: np.ndarray) -> np.ndarray:
    """(N, 3) H β_i of (N, 3k) bias states (the array itself when k = 1: do not modify it)."""
    if bias.shape[1] == 3:
        return bias
    # column blocks, not a reshape: a reshape of the column-major state would copy it first
    out = bias[:, 0:3] + bias[:, 3:6]
    for k in range(6, bias.shape[1], 3):
        out += bias[:, k:k + 3]
    return out


def measured_bias_cov(bias_cov: np.ndarray) -> np.ndarray:
    """(3, 3) H P Hᵀ."""
    if bias_cov.shape[0] == 3:
        return bias_cov
    H = measurement_matrix(bias_cov.shape[0])
    return H @ bias_cov @ H.T


def normalize_log_weights(log_weights: np.ndarray) -> np.ndarray:
    """Log-weights shifted so that they sum to one in linear space (log-sum-exp)."""
    m = np.max(log_weights)
    return log_weights - (m + np.log(np.sum(np.exp(log_weights - m))))


def effective_sample_size(log_weights: np.ndarray) -> float:
    """ESS = 1 / Σ w² of normalised weights."""
    return effective_sample_size_of_weights(np.exp(normalize_log_weights(log_weights)))


def effective_sample_size_of_weights(weights: np.ndarray) -> float:
    """ESS = 1 / Σ w² of (N,) normalised linear weights."""
    return float(1.0 / np.dot(weights, weights))


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling indices, the algorithm of `filterpy.monte_carlo.systematic_resample`.

    filterpy's version walks the cumulative sum in a Python loop and draws its offset from
    numpy's global generator; this one draws the single offset from ``rng`` and uses
    `np.searchsorted`, with identical output for the same offset (tested).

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
    """Roughening after resampling (Gordon et al. 1993).

    Jitters each axis by ``scale`` × the cloud's spread × N^(−1/3), so duplicated particles
    separate.
    """
    particles = _check_particles(particles)
    if scale <= 0:
        return particles
    n = particles.shape[0]
    spread = np.ptp(particles, axis=0)
    return particles + rng.standard_normal(particles.shape) * (scale * spread * n ** (-1.0 / 3.0))


#: θ variance (rad²) above which a cloud's wrapped deviations understate its spread (σ 0.5 rad).
WIDE_THETA_VAR = 0.25
#: θ variance of a uniform belief on the circle (rad²): the Gaussian whose density best fits
#: uniformly spread wrapped errors, and wide enough that its 95 % interval holds the whole circle.
UNIFORM_THETA_VAR = math.pi ** 2 / 3


def weighted_mean_cov(particles: np.ndarray, log_weights: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (circular for θ) and covariance (θ deviations wrapped about the mean).

    When the θ deviations' variance exceeds `WIDE_THETA_VAR` (the cloud barely knows θ, e.g. a
    symmetric object without the glance), θ's mean is the exact circular mean and its variance
    the wrapped-normal one, −2 ln of the mean resultant (`_circular_theta_var`).

    Returns:
        ``(mean (3,), cov (3, 3))``.
    """
    return mean_cov(particles, np.exp(normalize_log_weights(log_weights)))


def mean_cov(particles: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`weighted_mean_cov` from (N,) normalised linear weights: ``(mean (3,), cov (3, 3))``."""
    w = weights
    mean = np.empty(3)
    mean[:2] = w @ particles[:, :2]
    # θ: weighted mean of the deviations from a reference particle, wrapped — the circular mean
    # for a narrow cloud, without 2 × N sin/cos; a wide one (an ambiguous θ) takes the exact one.
    ref = float(particles[int(np.argmax(w)), 2])
    dth = wrap_fast(particles[:, 2] - ref)
    mean[2] = float(wrap_angle(ref + w @ dth))
    dev = particles - mean
    _wrap_in_place(dev[:, 2])
    cov = (dev * w[:, None]).T @ dev
    if cov[2, 2] > WIDE_THETA_VAR:  # a cloud that barely knows θ: the wrapped-normal variance
        cov = _circular_theta_var(cov, float(w @ np.cos(dev[:, 2])))
    return mean, 0.5 * (cov + cov.T)


def _circular_theta_var(cov: np.ndarray, resultant: float) -> np.ndarray:
    """``cov`` with θ's variance raised toward the wrapped-normal one, at most `UNIFORM_THETA_VAR`.

    The wrapped-normal variance is −2 ln C (C = Σ w cos(θ − mean)).

    Deviations wrapped to (−π, π] understate a wide cloud's spread (a wrapped Gaussian of σ 1.7 rad
    shows 0.81 σ²); −2 ln C is the variance of the wrapped Gaussian with that mean resultant. It
    is capped at the uniform circle's π²/3, which already covers every angle at 95 %, because a
    wider Gaussian only lowers the likelihood it gives each angle. The θ row and column are
    rescaled, so the correlations (and positive definiteness) are kept.
    """
    var = (UNIFORM_THETA_VAR if resultant <= math.exp(-UNIFORM_THETA_VAR / 2)
           else -2.0 * math.log(min(resultant, 1.0)))
    if var <= cov[2, 2]:
        return cov
    d = np.array([1.0, 1.0, math.sqrt(var / cov[2, 2])])
    return cov * d[:, None] * d[None, :]
