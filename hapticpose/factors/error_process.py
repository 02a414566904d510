"""The correlated measurement-error model: a slowly varying bias as a Gaussian Markov chain.

The observation model's error is mostly a bias that drifts slowly within an episode (lag-1
autocorrelation 0.97 on cyl30). We split the critic covariance R_t into a bias part B_t = ρ R_t
and a white part W_t = (1 − ρ) R_t, and model the bias as a first-order Gauss–Markov (AR(1))
process with correlation time τ, so b_{t+1} = φ b_t + w_t, φ = exp(−Δt / τ).

In the graph this is one prior ``b_0 ~ N(0, B_0)`` and, per step, the linear factor
``b_{t+1} − φ_t b_t ~ N(0, (1 − φ_t²) B_{t+1})`` (exact AR(1), so the filtering and smoothing
marginals are exact too; a chain of built-in random-walk links with unary priors has the same
interior precision but doubles the variance near its ends — at the newest node, where a filter
reads it). A time gap just lowers φ_t.

Optionally part of the bias is constant over the episode, κ ~ N(0, ρ_c R_0): the measured bias
is then κ + b_t, and the chain becomes (b_{t+1} − κ) − Φ(b_t − κ) ... written on the total bias
d_t = κ + b_t as ``d_{t+1} − Φ d_t − (I − Φ) κ ~ N(0, ·)`` with ``d_0 − κ ~ N(0, ρ R_0)``. With a
glance, d_0 = z_0 − s_0 is nearly known, and its constant part stays known for the whole episode.

Pure numpy; no GTSAM.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class BiasProcess:
    """Parameters of the measurement-bias process.

    Attributes:
        fraction: ρ in [0, 1): share of the critic covariance that is the slowly varying AR(1)
            bias, one for all axes or one per axis (x, y, θ) (0 disables the bias state: the
            critic covariance is then white noise).
        constant_fraction: ρ_c: share that is constant over an episode (a bias that never
            decays), one or per axis. Needs ``fraction > 0``; the white part is 1 − ρ − ρ_c.
            Its covariance is ρ_c R_0 (R at the first usable step, so batch and online
            estimators agree).
        tau_s: correlation time τ of the bias, seconds: one for all axes or one per axis
            (x, y, θ) — on cyl30 the θ error decorrelates about twice as fast as x.
        max_gap_factor: a time gap of k nominal steps inflates the motion-prior covariance by
            k (capped at this factor) and lowers the bias link's φ to exp(−k Δt/τ).
    """

    fraction: float | tuple[float, float, float] = 0.9
    constant_fraction: float | tuple[float, float, float] = 0.0
    tau_s: float | tuple[float, float, float] = 10.0
    max_gap_factor: float = 50.0

    def __post_init__(self) -> None:
        for name in ("fraction", "constant_fraction"):
            if np.shape(getattr(self, name)) not in ((), (3,)):
                raise ValueError(f"BiasProcess.{name} must be one number or one per axis")
        rho = np.asarray(self.fraction, dtype=np.float64)
        rho_c = np.asarray(self.constant_fraction, dtype=np.float64)
        if not ((rho >= 0.0) & (rho < 1.0)).all():
            raise ValueError(f"BiasProcess.fraction must be in [0, 1), got {self.fraction}")
        if (rho_c < 0).any() or (rho + rho_c >= 1.0).any():
            raise ValueError("BiasProcess: need constant_fraction >= 0 and "
                             "fraction + constant_fraction < 1")
        if (rho_c > 0).any() and not (rho > 0).all():
            raise ValueError("BiasProcess.constant_fraction needs fraction > 0")
        if (rho > 0).any() and not (rho > 0).all():
            raise ValueError("BiasProcess.fraction must be > 0 on every axis or 0 on all")
        if np.min(self.tau_s) <= 0 or np.shape(self.tau_s) not in ((), (3,)):
            raise ValueError(f"BiasProcess.tau_s must be > 0 s, got {self.tau_s}")
        if self.max_gap_factor < 1:
            raise ValueError(f"BiasProcess.max_gap_factor must be >= 1, got {self.max_gap_factor}")

    # Derived once per (frozen) instance: the online estimators read them at every step.
    @cached_property
    def enabled(self) -> bool:
        """Whether a bias state is used at all."""
        return bool(np.all(np.asarray(self.fraction) > 0.0))

    @cached_property
    def has_constant(self) -> bool:
        """Whether the episode-constant bias component is modelled."""
        return bool(np.any(np.asarray(self.constant_fraction) > 0.0))

    @cached_property
    def _split_masks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(3, 3) multipliers D D of the constant, AR(1) and white parts (see `split`)."""
        rho = np.broadcast_to(np.asarray(self.fraction, dtype=np.float64), (3,))
        rho_c = np.broadcast_to(np.asarray(self.constant_fraction, dtype=np.float64), (3,))
        return (axis_scale_outer(rho_c), axis_scale_outer(rho),
                axis_scale_outer(1.0 - rho - rho_c))

    @cached_property
    def _tau(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.tau_s, dtype=np.float64), (3,))

    def split(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Split critic covariances R (..., 3, 3) into (constant, AR(1), white) parts.

        Per-axis shares scale R as D R D with D = diag(√share), so each part stays symmetric
        positive semi-definite and, for a diagonal R, takes exactly that share of each axis.
        """
        R = np.asarray(R, dtype=np.float64)
        if np.ndim(self.fraction) == 0 and np.ndim(self.constant_fraction) == 0:
            white = 1.0 - self.fraction - self.constant_fraction
            return self.constant_fraction * R, self.fraction * R, white * R
        constant, ar1, white = self._split_masks
        return R * constant, R * ar1, R * white

    def phi(self, dt_s: float | np.ndarray) -> np.ndarray:
        """Per-axis AR(1) coefficients φ = exp(−Δt/τ): shape ``dt_s.shape + (3,)``."""
        return np.exp(-np.asarray(dt_s, dtype=np.float64)[..., None] / self._tau)


def axis_scale_outer(scale: np.ndarray | float) -> np.ndarray:
    """(3, 3) d dᵀ with d = √scale.

    D cov D is ``cov * axis_scale_outer(scale)`` elementwise.
    """
    d = np.sqrt(np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,)))
    return d[:, None] * d[None, :]


def scale_axes(cov: np.ndarray, scale: np.ndarray | float) -> np.ndarray:
    """D cov D with D = diag(√scale): covariances (..., 3, 3) scaled per axis (x, y, θ)."""
    return np.asarray(cov, dtype=np.float64) * axis_scale_outer(scale)


def split_covariance(R: np.ndarray, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Split critic covariances into bias and white parts.

    Args:
        R: (T, 3, 3) critic covariance [mm², mm², rad²].
        fraction: ρ.

    Returns:
        ``(B, W)``: (T, 3, 3) each, B = ρ R, W = (1 − ρ) R.
    """
    R = np.asarray(R, dtype=np.float64)
    return fraction * R, (1.0 - fraction) * R


def gap_factors(dt_s: np.ndarray, nominal_dt_s: float, max_factor: float) -> np.ndarray:
    """How many nominal steps each interval spans (≥ 1, ≤ ``max_factor``).

    Args:
        dt_s: (T-1,) step lengths, seconds.
        nominal_dt_s: the nominal step, seconds (> 0).
        max_factor: cap.

    Returns:
        (T-1,) factors.
    """
    dt_s = np.asarray(dt_s, dtype=np.float64)
    return np.clip(dt_s / nominal_dt_s, 1.0, max_factor)


def ar1_link_covariances(B: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Covariance of ``b_{t+1} − φ_t b_t`` for each interval.

    Args:
        B: (T, 3, 3) bias marginal covariance per step.
        phi: (T-1, 3) per-axis AR(1) coefficients Φ = diag(φ) of each interval, in [0, 1)
            (0: an interval so much longer than τ that φ = exp(−Δt/τ) underflows; the bias
            forgets, and the link is the marginal B).

    Returns:
        (T-1, 3, 3) ``B_{t+1} − Φ B_{t+1} Φ`` (so a stationary B stays the marginal).
    """
    B = np.asarray(B, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    if phi.shape != (B.shape[0] - 1, 3):
        raise ValueError(f"phi must have shape ({B.shape[0] - 1}, 3), got {phi.shape}")
    if ((phi < 0) | (phi >= 1)).any():
        raise ValueError("phi must be in [0, 1)")
    return ar1_innovation(B[1:], phi)


def ar1_innovation(B_next: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``B_next − Φ B_next Φ``: the innovation covariance of one link, unchecked.

    Args:
        B_next: (..., 3, 3) bias marginal covariance at the newer step.
        phi: (..., 3) per-axis coefficients of the interval, in [0, 1) (`BiasProcess.phi`).
    """
    return B_next * (1.0 - phi[..., :, None] * phi[..., None, :])


def nominal_dt(time_s: np.ndarray, default_s: float = 0.11) -> float:
    """Median step of a time column (``default_s`` when it has fewer than two rows)."""
    time_s = np.asarray(time_s, dtype=np.float64)
    if time_s.shape[0] < 2:
        return default_s
    return float(np.median(np.diff(time_s)))
