"""Particle filter with θ hypotheses: a multimodal belief where the haptics cannot tell θ.

A symmetric object feels the same at θ and θ + 2π/K, so the observation model's θ is right up to
a turn o_k = 2π k / K that the grasp fixes for the whole episode
(`hapticpose.estimation.theta_hypotheses`). This estimator keeps one Gaussian θ belief per
hypothesis beside the particle filter's position:

- **Position**: the particle filter (`ParticleFilterCore`, the ``pf`` calibration), unchanged.
- **θ**: a bank of K Kalman filters over ``[θ, b_c, b_a]`` (the pose, the episode-constant and
  the AR(1) parts of the observation model's θ error). Hypothesis k reads the measurement as
  ``z_θ − o_k = θ + b_c + b_a + v``. Its θ noise model (measurement and motion scales, constant
  and AR(1) shares, τ, residual scale) is the calibration's ``pf-modes`` entry: the causal fit
  redone with every validation episode's θ read under its own hypothesis. A share u of rows
  (the hypotheses' outlier share) carries no θ information: each update is the
  probabilistic-data-association mix of "inlier" and "no update" (`bank_update`), which keeps
  one wild row from swinging the hypotheses' weights. Each hypothesis' weight grows by its
  predictive likelihood, from the prior π at the start.

Every covariance the learned models give is diagonal, so position and θ are independent under
the model and the two parts are exact factors of one posterior; within a hypothesis θ is linear-
Gaussian, so a Kalman filter (not particles, which degenerate on the constant part) is exact.

The belief is a K-mode mixture (`mode_summary`): the mean is the position with the dominant
mode's θ (never a circular mean across modes); the covariance holds the position block and θ's
second moment about that θ over all modes. Trajectories carry ``modes`` (T, K, 3),
``mode_weights`` (T, K) and ``mode_covs`` (T, K, 3, 3).

Shapes: bank means ``x`` (K, 3) [θ rad, b_c rad, b_a rad] (θ unwrapped), covariances ``P``
(K, 3, 3), log-weights (K,).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.estimation.filters import pf_core
from hapticpose.estimation.filters.particle import (
    ParticleFilter,
    ParticleFilterConfig,
    ParticleFilterCore,
)
from hapticpose.estimation.fusion import (
    EpisodeArrays,
    EstimatorConfigError,
    FusionConfig,
    calibration_entry,
    model_arrays,
    residual_scaled,
    run_causal,
)
from hapticpose.estimation.online import EstimationModels, with_start_prior
from hapticpose.estimation.theta_hypotheses import ThetaHypotheses
from hapticpose.estimation.trajectory import Trajectory

_LOG_2PI = math.log(2.0 * math.pi)
#: the measurement row of the bank's state [θ, b_c, b_a]
_H = np.array([1.0, 1.0, 1.0])
#: prior variance of θ before any measurement without the glance [rad²] (diffuse)
DIFFUSE_THETA_VAR = 1e4


def bank_predict(x: np.ndarray, P: np.ndarray, delta_theta: float, q_theta: float, phi: float,
                 ar_var: float) -> tuple[np.ndarray, np.ndarray]:
    """One motion step of every hypothesis' θ filter.

    Args:
        x: (K, 3) means.
        P: (K, 3, 3) covariances.
        delta_theta: motion prior of θ [rad].
        q_theta: the variance of that motion prior [rad²].
        phi: the AR(1) bias' coefficient over the step.
        ar_var: the AR(1) bias' stationary variance [rad²].

    Returns:
        ``(x (K, 3), P (K, 3, 3))``.
    """
    F = np.diag([1.0, 1.0, phi])
    x = x @ F.T + np.array([delta_theta, 0.0, 0.0])
    P = F @ P @ F.T + np.diag([q_theta, 0.0, (1.0 - phi * phi) * ar_var])
    return x, 0.5 * (P + np.swapaxes(P, 1, 2))


def bank_update(x: np.ndarray, P: np.ndarray, log_weights: np.ndarray, z_theta: float,
                white_var: float, offsets_rad: np.ndarray, outlier: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update of every hypothesis: ``z_θ − o_k = θ + b_c + b_a + v``, v ~ N(0, w).

    With probability u the row says nothing of θ; the update is the mixture of the Kalman update
    (weight β, its posterior share of being an inlier) and no update (probabilistic data
    association: mean x + β K ν, covariance P − β K s Kᵀ + β (1 − β) (K ν)(K ν)ᵀ). The
    hypothesis' log-weight grows by log[(1 − u) N(ν; 0, s) + u / 2π].

    Args:
        x: (K, 3) means.
        P: (K, 3, 3) covariances.
        log_weights: (K,) normalised.
        z_theta: the measured θ [rad].
        white_var: w [rad²].
        offsets_rad: (K,) o_k.
        outlier: u.

    Returns:
        ``(x, P, log_weights)`` after the update (log-weights normalised).
    """
    nu = pf_core.wrap_fast(z_theta - offsets_rad - x @ _H)              # (K,)
    PH = P @ _H                                                         # (K, 3)
    s = PH @ _H + white_var                                             # (K,)
    gain = PH / s[:, None]
    log_in = -0.5 * (nu * nu / s + np.log(s) + _LOG_2PI)
    if outlier > 0:
        log_total = np.logaddexp(math.log1p(-outlier) + log_in, math.log(outlier) - _LOG_2PI)
        beta = np.exp(math.log1p(-outlier) + log_in - log_total)
    else:
        log_total, beta = log_in, np.ones_like(log_in)
    step = gain * nu[:, None]                                           # (K, 3)
    x = x + beta[:, None] * step
    P = (P - beta[:, None, None] * s[:, None, None] * gain[:, :, None] * gain[:, None, :]
         + (beta * (1.0 - beta))[:, None, None] * step[:, :, None] * step[:, None, :])
    return x, 0.5 * (P + np.swapaxes(P, 1, 2)), pf_core.normalize_log_weights(log_weights
                                                                             + log_total)


def mode_summary(xy_mean: np.ndarray, xy_cov: np.ndarray, theta: np.ndarray,
                 theta_var: np.ndarray, weights: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The mixture belief of a position (2,) ± (2, 2) and K θ modes.

    Args:
        xy_mean: (2,) the position's mean.
        xy_cov: (2, 2) the position's covariance.
        theta: (K,) the modes' θ [rad].
        theta_var: (K,) their variances [rad²].
        weights: (K,) their normalised weights.

    Returns:
        ``(mean (3,), cov (3, 3), modes (K, 3), mode_covs (K, 3, 3))``: the position with the
        dominant mode's θ; the position block and θ's second moment about that θ over every mode
        (no cross terms: the factors are independent); each mode's mean and covariance.
    """
    K = theta.shape[0]
    dom = int(np.argmax(weights))
    theta_dom = float(pf_core.wrap_fast(theta[dom]))
    spread = float(weights @ (theta_var + pf_core.wrap_fast(theta - theta_dom) ** 2))
    cov = np.zeros((3, 3))
    cov[:2, :2] = xy_cov
    cov[2, 2] = spread
    modes = np.empty((K, 3))
    modes[:, :2], modes[:, 2] = xy_mean, pf_core.wrap_fast(theta)
    covs = np.repeat(cov[None], K, axis=0)
    covs[:, 2, 2] = theta_var
    return np.r_[xy_mean, theta_dom], cov, modes, covs


@dataclass(frozen=True)
class HypothesisFilterConfig(ParticleFilterConfig):
    """`ParticleFilterConfig` (the position's filter) plus the θ hypotheses.

    Attributes:
        hypotheses: the fitted θ hypotheses (their prior and outlier share are used here).
        theta_variance_factor: turns the θ variance of the measurement covariance the core is
            given (scaled for the position's filter) into the θ bank's.
        theta_motion_factor: the same for the motion prior's θ variance.
        theta_constant_share: share of the bank's θ measurement variance that is the
            episode-constant error.
        theta_ar_share: the share that is the AR(1) error (the rest is white).
        theta_tau_s: the AR(1) error's correlation time [s].
    """

    hypotheses: ThetaHypotheses = ThetaHypotheses(prior=(1.0,), theta_scale=1.0)
    theta_variance_factor: float = 1.0
    theta_motion_factor: float = 1.0
    theta_constant_share: float = 0.0
    theta_ar_share: float = 0.0
    theta_tau_s: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.hypotheses, ThetaHypotheses):
            raise EstimatorConfigError("hypotheses must be a ThetaHypotheses")
        for name in ("theta_variance_factor", "theta_motion_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise EstimatorConfigError(f"{name} must be > 0, got {value!r}")
        if not (0 <= self.theta_ar_share and 0 <= self.theta_constant_share and
                self.theta_ar_share + self.theta_constant_share < 1):
            raise EstimatorConfigError("theta_ar_share and theta_constant_share must be >= 0 "
                                       "and leave a white share")
        if not (math.isfinite(self.theta_tau_s) and self.theta_tau_s > 0):
            raise EstimatorConfigError(f"theta_tau_s must be > 0, got {self.theta_tau_s!r}")


class HypothesisFilterCore(ParticleFilterCore):
    """The particle filter's position and a Kalman bank over the θ hypotheses (on arrays)."""

    cfg: HypothesisFilterConfig

    def reset(self, glance: np.ndarray | None = None,
              glance_cov: np.ndarray | None = None) -> None:
        """Start an episode (``glance`` (3,): the first pose's prior when given).

        ``glance_cov`` (3, 3) is that prior's covariance (None: the fusion's glance covariance).
        """
        super().reset(glance, glance_cov)
        hyp = self.cfg.hypotheses
        self.offsets = hyp.offsets_rad
        K = hyp.order
        self.bank_x = np.zeros((K, 3))
        self.bank_P = np.zeros((K, 3, 3))
        self.bank_log_weights = np.log(np.maximum(np.asarray(hyp.prior), 1e-300))
        self.bank_log_weights = pf_core.normalize_log_weights(self.bank_log_weights)
        self._bank_started = False
        self._error_prior_pending = False
        #: the last step's (modes (K, 3), mode_weights (K,), mode_covs (K, 3, 3)), or None
        self.last_modes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        #: θ offset of the last step's dominant hypothesis [rad]
        self.dominant_offset = 0.0

    def _fuse(self, z: np.ndarray, R: np.ndarray, delta: np.ndarray | None,
              Q: np.ndarray | None, gap: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        mean, cov = super()._fuse(z, R, delta, Q, gap)
        z = np.asarray(z, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        finite = bool(np.isfinite(z).all() and np.isfinite(R).all())
        var = float(R[2, 2]) * self.cfg.theta_variance_factor if finite else None
        self._bank_step(float(z[2]) if finite else None, var,
                        None if delta is None else float(np.asarray(delta)[2]),
                        None if Q is None
                        else float(np.asarray(Q)[2, 2]) * self.cfg.theta_motion_factor, gap)
        if not self._bank_started:
            return mean, cov
        theta, theta_var = self.bank_x[:, 0], self.bank_P[:, 0, 0]
        weights = np.exp(self.bank_log_weights)
        mean, cov, modes, covs = mode_summary(mean[:2], cov[:2, :2], theta, theta_var, weights)
        self.last_modes = (modes, weights, covs)
        self.dominant_offset = float(self.offsets[int(np.argmax(weights))])
        return mean, cov

    def _bank_step(self, z_theta: float | None, var: float | None, delta_theta: float | None,
                   q_theta: float | None, gap: float) -> None:
        cfg, hyp = self.cfg, self.cfg.hypotheses
        if not self._bank_started:
            if self.glance is None and z_theta is None:
                return  # nothing known yet
            self._bank_started = True
            const = cfg.theta_constant_share * (var if var is not None else 0.0)
            ar = cfg.theta_ar_share * (var if var is not None else 0.0)
            theta0 = float(self.glance[2]) if self.glance is not None else 0.0
            theta_var = (float(self.glance_cov[2, 2]) if self.glance is not None
                         else DIFFUSE_THETA_VAR)
            if self.glance is None:  # the diffuse prior sits on each hypothesis' own reading
                theta0 = z_theta - self.offsets
            self.bank_x = np.zeros((hyp.order, 3))
            self.bank_x[:, 0] = theta0
            self.bank_P = np.repeat(np.diag([theta_var, const, ar])[None], hyp.order, axis=0)
            self._ar_var = ar
            # started from the glance alone: the error's prior waits for the first measurement
            self._error_prior_pending = var is None
        elif delta_theta is not None and q_theta is not None:
            if var is not None:  # the AR(1) error's variance follows the critic, as in the pf
                self._ar_var = cfg.theta_ar_share * var
            phi = math.exp(-gap * cfg.fusion.default_dt_s / cfg.theta_tau_s)
            self.bank_x, self.bank_P = bank_predict(self.bank_x, self.bank_P, delta_theta,
                                                    q_theta, phi, self._ar_var)
        if z_theta is not None and var is not None:
            if self._error_prior_pending:
                self.bank_P[:, 1, 1] += cfg.theta_constant_share * var
                self.bank_P[:, 2, 2] += cfg.theta_ar_share * var
                self._error_prior_pending = False
            white = (1.0 - cfg.theta_constant_share - cfg.theta_ar_share) * var
            self.bank_x, self.bank_P, self.bank_log_weights = bank_update(
                self.bank_x, self.bank_P, self.bank_log_weights, z_theta, white, self.offsets,
                hyp.outlier)


class HypothesisParticleFilter(ParticleFilter):
    """Particle filter with θ hypotheses: ``HypothesisParticleFilter(models, cfg, rng)``.

    Registered as ``pf-modes``. Position is the ``pf`` estimator's; θ's noise model and the
    residual scale are the calibration's ``pf-modes`` entry, θ's residual read against the
    dominant hypothesis.
    """

    causal = True
    config_class = HypothesisFilterConfig
    core_class = HypothesisFilterCore
    cfg: HypothesisFilterConfig
    core: HypothesisFilterCore

    @classmethod
    def from_models(cls, models: EstimationModels, *, seed: int = 0, n_particles: int = 2000,
                    student_nu: float | None | str = "calibrated",
                    **options: Any) -> HypothesisParticleFilter:
        """Build from a model set whose calibration holds ``theta_hypotheses``.

        The position filter is built as ``pf`` is (`ParticleFilter.from_models`); a set
        calibrated before θ hypotheses existed needs ``hapticpose calibrate`` (one-line error).
        """
        calibration = getattr(models, "calibration", None) or {}
        raw = calibration.get("theta_hypotheses")
        entry = calibration_entry(models, "pf-modes")
        if raw is None or entry is None:
            raise EstimatorConfigError("this model set's calibration has no θ hypotheses: run "
                                       "`hapticpose calibrate` on it first")
        try:
            hyp = ThetaHypotheses.from_dict(raw.get("fit", raw))
            theta_fusion = FusionConfig.from_dict(entry["fusion"])
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise EstimatorConfigError(f"calibration of 'pf-modes': {exc}") from None
        base = ParticleFilter.from_models(models, seed=seed, n_particles=n_particles,
                                          student_nu=student_nu, **options).cfg
        fusion = FusionConfig.from_options(base.fusion, **{
            k: v for k, v in (("residual_scale", theta_fusion.residual_scale),
                              ("residual_scale_glance", theta_fusion.residual_scale_glance))
            if k not in options})

        def theta(v: Any) -> float:
            return float(np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))[2])

        bias = theta_fusion.bias
        cfg = HypothesisFilterConfig(
            fusion=fusion, n_particles=base.n_particles, student_nu=base.student_nu,
            hypotheses=hyp,
            theta_variance_factor=theta(theta_fusion.measurement_scale)
            / theta(fusion.measurement_scale),
            theta_motion_factor=theta(theta_fusion.motion_scale) / theta(fusion.motion_scale),
            theta_constant_share=theta(bias.constant_fraction) if bias.enabled else 0.0,
            theta_ar_share=theta(bias.fraction) if bias.enabled else 0.0,
            theta_tau_s=theta(bias.tau_s))
        return cls(models, cfg, np.random.default_rng(seed))

    def _residual_measurement(self, z: np.ndarray) -> np.ndarray:
        """θ read under the dominant hypothesis (the residual scale's θ is within-hypothesis)."""
        z = np.array(z, dtype=np.float64)
        z[2] -= self.core.dominant_offset
        return z

    def estimate(self, episode: Episode, glance: np.ndarray | None = None) -> Trajectory:
        """Run causally over ``episode``; the trajectory carries every step's modes."""
        start = time.perf_counter()
        self.reset(glance)
        arrays = model_arrays(self.models, episode, self.inputs.glance, self.cfg.fusion)
        K = self.cfg.hypotheses.order

        def run(rows: EpisodeArrays) -> tuple[np.ndarray, ...]:
            T = len(rows)
            modes, mode_w = np.empty((T, K, 3)), np.empty((T, K))
            mode_covs, offset = np.empty((T, K, 3, 3)), np.zeros(T)

            def record(t: int) -> None:
                if self.core.last_modes is None:  # nothing known yet: the prior as every mode
                    modes[t], mode_w[t], mode_covs[t] = self.core.pose_prior[0], 1.0 / K, \
                        self.core.pose_prior[1]
                else:
                    modes[t], mode_w[t], mode_covs[t] = self.core.last_modes
                offset[t] = self.core.dominant_offset

            mean, cov = run_causal(self.core, rows, after_step=record)
            modes[..., 2] = pf_core.wrap_fast(modes[..., 2])
            against_dominant = replace(rows, z=rows.z - np.c_[np.zeros((T, 2)), offset])
            scaled = residual_scaled(against_dominant, mean, cov, self.cfg.fusion,
                                     glance=glance is not None, two_sided=False)
            # the residual scale's factors, carried into every mode
            factor = np.sqrt(np.einsum("tii->ti", scaled) / np.einsum("tii->ti", cov))
            mode_covs = mode_covs * (factor[:, None, :, None] * factor[:, None, None, :])
            return mean, scaled, modes, mode_w, mode_covs

        mean, scaled, modes, mode_w, mode_covs = with_start_prior(self, episode, arrays, run)
        ms = 1e3 * (time.perf_counter() - start) / len(episode)
        return Trajectory(mean=mean, cov=scaled, ms_per_step=ms, gated=arrays.gated,
                          modes=modes, mode_weights=mode_w, mode_covs=mode_covs)


__all__ = ["HypothesisFilterConfig", "HypothesisFilterCore", "HypothesisParticleFilter",
           "bank_predict", "bank_update", "mode_summary"]
