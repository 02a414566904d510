"""Particle filter over the object pose with a Rao-Blackwellised measurement bias.

Particles carry the pose s (3,); each also carries the mean of its bias b given its pose path
(a per-particle Kalman filter; the covariance is shared because the bias model is linear). The
proposal is the learned motion prior; weights are log-space Student-t likelihoods of the
measurement z = s + b + v; systematic resampling when the effective sample size drops, then
roughening; θ is averaged on the circle; when the measurement has been far from every particle for
several steps the filter re-seeds part of the cloud around it (weight-collapse recovery).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hapticpose.data.episode import wrap_angle
from hapticpose.estimation.envelope import pose_prior
from hapticpose.estimation.filters import pf_core
from hapticpose.estimation.fusion import (
    EstimatorConfigError,
    FusionConfig,
    calibration_entry,
    check_glance,
    fusion_config_for,
)
from hapticpose.estimation.online import EstimationModels, FusedFilter, OnlineCore


@dataclass(frozen=True)
class ParticleFilterConfig:
    """Particle-filter settings.

    Attributes:
        fusion: shared fusion config (bias process, scales, glance).
        n_particles: number of particles.
        student_nu: degrees of freedom of the Student-t likelihood (``None``: Gaussian). 30
            keeps a Gaussian core while the log-weight of an outlier still grows only
            logarithmically in its distance.
        ess_threshold: resample when ESS < this × N.
        roughening: roughening scale (0 disables).
        collapse_mahalanobis2: a step counts as collapsed when even the closest particle is
            farther than this (squared Mahalanobis, 3 dof; 25 ≈ p < 2e-5).
        collapse_patience: consecutive collapsed steps before re-seeding.
        reseed_fraction: share of particles re-seeded around the measurement.
        proposal: ``optimal`` (the locally optimal Gaussian proposal given the measurement,
            which the linear measurement model allows; far fewer resamples) or ``prior`` (the
            bootstrap proposal from the motion prior alone).
        proposal_gate_m2: squared Mahalanobis distance beyond which a measurement is not used
            in the proposal (16.3 = χ²₃ 0.999).
    """

    fusion: FusionConfig = field(default_factory=FusionConfig)
    n_particles: int = 2000
    student_nu: float | None = 30.0
    ess_threshold: float = 0.5
    roughening: float = 0.05
    collapse_mahalanobis2: float = 25.0
    collapse_patience: int = 3
    reseed_fraction: float = 0.5
    proposal: str = "optimal"
    proposal_gate_m2: float = 16.3

    def __post_init__(self) -> None:
        if self.n_particles < 2:
            raise EstimatorConfigError(f"n_particles must be >= 2, got {self.n_particles}")
        if self.student_nu is not None and self.student_nu <= 0:
            raise EstimatorConfigError(f"student_nu must be > 0, got {self.student_nu}")
        if not 0 < self.ess_threshold <= 1 or not 0 < self.reseed_fraction <= 1:
            raise EstimatorConfigError("ess_threshold and reseed_fraction must be in (0, 1]")
        if self.proposal not in ("optimal", "prior"):
            raise EstimatorConfigError(f"proposal must be 'optimal' or 'prior', got "
                                       f"{self.proposal!r}")


def gaussian_posterior(prior_mean: np.ndarray, prior_cov: np.ndarray, z: np.ndarray,
                       R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), cov (3, 3)) of the pose given a Gaussian prior and one measurement z ~ N(s, R).

    θ's innovation is wrapped, so the mean's θ is on the prior's branch. The information form
    keeps an axis of a diffuse prior (variance ~1e8) exact: its posterior is the measurement's.
    """
    info = np.linalg.inv(np.asarray(prior_cov, dtype=np.float64))
    R_inv = np.linalg.inv(np.asarray(R, dtype=np.float64))
    cov = np.linalg.inv(info + R_inv)
    cov = 0.5 * (cov + cov.T)
    innovation = np.asarray(z, dtype=np.float64) - prior_mean
    innovation[2] = wrap_angle(innovation[2])
    return prior_mean + cov @ R_inv @ innovation, cov


class ParticleFilterCore(OnlineCore):
    """The particle filter on arrays: one `step` per (z, R, delta, Q); no learned models."""

    def __init__(self, cfg: ParticleFilterConfig, rng: np.random.Generator):
        """Args: cfg: settings; rng: the generator every draw comes from."""
        self.cfg = cfg
        self.rng = rng
        #: Optional observer of every step's (N, 3) particles and (N,) log-weights (a live view).
        self.step_hook: Callable[[np.ndarray, np.ndarray], None] | None = None
        #: (mean (3,), cov (3, 3)) returned while nothing is known (no glance, no measurement)
        self.pose_prior = pose_prior(None)
        self.reset(None)

    def reset(self, glance: np.ndarray | None = None,
              glance_cov: np.ndarray | None = None) -> None:
        """Start an episode (glance (3,) as the first pose's prior when given).

        ``glance_cov`` (3, 3) is that prior's covariance (None: the fusion's glance covariance).
        """
        self.glance = check_glance(glance)
        self.glance_cov = self.cfg.fusion.prior_cov(glance_cov)
        # a prior of its own covariance (the start prior) may be far wider than the first
        # measurement: the particles are then drawn from the Gaussian posterior of the two
        self.posterior_start = self.glance is not None and glance_cov is not None
        self.particles: np.ndarray | None = None
        # (N, ·) state arrays are column-major: pf_core's fast layout (its module docstring)
        self.bias = np.zeros((self.cfg.n_particles, self.bias_dim), order="F")
        self.bias_cov = np.zeros((self.bias_dim, self.bias_dim))
        #: (N,) log-weights, normalised after every change (so exp gives the weights directly)
        self.log_weights = np.full(self.cfg.n_particles, -np.log(self.cfg.n_particles))
        self.prev_B: np.ndarray | None = None
        self._phis: dict[float, np.ndarray] = {}
        self.collapsed_steps = 0
        self.resamples = 0
        self.reseeds = 0

    @property
    def bias_dim(self) -> int:
        """Dimension of the per-particle bias state: 3 (AR(1)) or 6 (constant + AR(1))."""
        return 6 if self.cfg.fusion.bias.has_constant else 3

    def _split(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stationary bias-state covariance (d, d), white covariance (3, 3))."""
        if not self.cfg.fusion.bias.enabled:
            return np.zeros((3, 3)), R
        Bc, Ba, W = self.cfg.fusion.bias.split(R)
        if not self.cfg.fusion.bias.has_constant:
            return Ba, W
        B = np.zeros((6, 6))
        B[:3, :3], B[3:, 3:] = Bc, Ba
        return B, W

    def _phi(self, gap: float) -> np.ndarray:
        if gap not in self._phis:  # nearly always the one nominal gap: computed once
            phi = self.cfg.fusion.bias.phi(gap * self.cfg.fusion.default_dt_s)
            self._phis[gap] = np.concatenate([np.ones(3), phi]) if self.bias_dim == 6 else phi
        return self._phis[gap]

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        return pf_core.measured_bias(self.bias), pf_core.measured_bias_cov(self.bias_cov)

    def step(self, *args: Any, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
        """Fuse one step (`_fuse`), then show the particles to `step_hook` when one is set."""
        out = self._fuse(*args, **kwargs)
        if self.step_hook is not None:
            self.step_hook(self.particles, self.log_weights)
        return out

    def _fuse(self, z: np.ndarray, R: np.ndarray, delta: np.ndarray | None,
              Q: np.ndarray | None, gap: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Fuse one step.

        Args:
            z: (3,) measurement, non-finite to skip it.
            R: (3, 3) critic covariance.
            delta: (3,) motion prior since the previous step (``None`` at the first).
            Q: (3, 3) its covariance.
            gap: nominal steps since the previous step.

        Returns:
            ``(mean (3,), cov (3, 3))`` of the pose.
        """
        cfg, rng = self.cfg, self.rng
        z = np.asarray(z, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        finite = bool(np.isfinite(z).all() and np.isfinite(R).all())
        B, W = self._split(R) if finite else (
            self.prev_B if self.prev_B is not None else np.zeros((self.bias_dim,) * 2), None)
        if self.particles is None:
            self._initialise(z if finite else None, R if finite else None, B)
            if self.particles is None:  # nothing to start from yet: the uninformed belief
                return self.pose_prior[0].copy(), self.pose_prior[1].copy()
            if (self.glance is None or self.posterior_start) and finite:
                # proposal was the posterior: no reweighting
                res = pf_core.innovations(z, self.particles, self._measured()[0])
                self.bias, self.bias_cov = pf_core.bias_update(self.bias, self.bias_cov, res, W)
                self.prev_B = B
                return pf_core.mean_cov(self.particles, np.exp(self.log_weights))
            if finite:  # glance prior: weight by the first measurement
                mb, mP = self._measured()
                res = pf_core.innovations(z, self.particles, mb)
                m2 = pf_core.mahalanobis2(res, mP + W)
                self.log_weights = pf_core.normalize_log_weights(
                    self.log_weights + pf_core.log_likelihood_m2(m2, cfg.student_nu))
        else:
            if delta is None or Q is None:
                raise ValueError("delta and Q are required after the first step")
            if cfg.fusion.bias.enabled:
                self.bias, self.bias_cov = pf_core.bias_predict(self.bias, self.bias_cov,
                                                                self._phi(gap), B)
            if finite:
                self._propose_and_weight(z, B, W, delta, Q)
            else:
                self.particles = pf_core.predict(self.particles, delta, Q, rng)
        weights = None
        if finite:
            weights = self._update(z, W)
            self.prev_B = B
        # the log-weights are normalised: their exp are the weights (one exp per step, not three)
        return pf_core.mean_cov(self.particles,
                                np.exp(self.log_weights) if weights is None else weights)

    def _initialise(self, z: np.ndarray | None, R: np.ndarray | None, B: np.ndarray) -> None:
        n = self.cfg.n_particles
        if self.posterior_start and z is not None:
            mean, cov = gaussian_posterior(self.glance, self.glance_cov, z, R)
            self.particles = pf_core.sample_gaussian(mean, cov, n, self.rng)
        elif self.glance is not None:
            self.particles = pf_core.sample_gaussian(self.glance, self.glance_cov, n, self.rng)
        elif z is not None:
            self.particles = pf_core.sample_gaussian(z, R, n, self.rng)
        else:
            return
        self.particles[:, 2] = wrap_angle(self.particles[:, 2])
        self.bias = np.zeros((n, self.bias_dim), order="F")
        self.bias_cov = np.array(B, dtype=np.float64)

    def _propose_and_weight(self, z: np.ndarray, B: np.ndarray, W: np.ndarray,
                            delta: np.ndarray, Q: np.ndarray) -> None:
        cfg = self.cfg
        mb, mP = self._measured()
        S = mP + W
        if cfg.proposal == "optimal":
            self.particles, m2 = pf_core.optimal_proposal(
                self.particles, delta, Q, z, mb, S, self.rng, cfg.proposal_gate_m2)
        else:
            self.particles = pf_core.predict(self.particles, delta, Q, self.rng)
            m2 = pf_core.mahalanobis2(pf_core.innovations(z, self.particles, mb), S)
        if m2.min() > cfg.collapse_mahalanobis2:
            self.collapsed_steps += 1
        else:
            self.collapsed_steps = 0
        if self.collapsed_steps >= cfg.collapse_patience:
            self._reseed(z, mP + W)
            m2 = pf_core.mahalanobis2(
                pf_core.innovations(z, self.particles, pf_core.measured_bias(self.bias)), S)
            self.collapsed_steps = 0
        ll = pf_core.log_likelihood_m2(m2, cfg.student_nu)
        self.log_weights = pf_core.normalize_log_weights(self.log_weights + ll)

    def _update(self, z: np.ndarray, W: np.ndarray) -> np.ndarray:
        """Bias Kalman update by each particle's residual, then ESS-triggered resampling.

        Returns:
            (N,) the weights after it (exp of the normalised log-weights).
        """
        cfg = self.cfg
        if self.collapsed_steps == 0:  # a measurement no particle explains must not teach the bias
            res = pf_core.innovations(z, self.particles, pf_core.measured_bias(self.bias))
            self.bias, self.bias_cov = pf_core.bias_update(self.bias, self.bias_cov, res, W)
        weights = np.exp(self.log_weights)
        if pf_core.effective_sample_size_of_weights(weights) < \
                cfg.ess_threshold * cfg.n_particles:
            idx = pf_core.systematic_resample(weights, self.rng)
            self.particles = np.asfortranarray(
                pf_core.roughen(self.particles[idx], cfg.roughening, self.rng))
            self.bias = np.asfortranarray(self.bias[idx])
            self.log_weights = np.full(cfg.n_particles, -np.log(cfg.n_particles))
            weights = np.exp(self.log_weights)
            self.resamples += 1
        return weights

    def _reseed(self, z: np.ndarray, S: np.ndarray) -> None:
        """Move the lowest-weight share of particles to the measurement, keeping the bias.

        A collapse means the pose left the cloud (a slip), so the re-seeded particles take the
        bias of donors drawn from the current weighted cloud and poses s ~ N(z − H β_donor, S),
        S = the predicted measured-bias covariance + the white covariance. (Resetting their
        bias to its prior mean instead would throw away what the filter has learned about the
        bias — with a glance, nearly all of it — and the particles sitting on the biased
        measurement would then explain it best and take over.)
        """
        n = self.cfg.n_particles
        k = max(1, int(round(self.cfg.reseed_fraction * n)))
        worst = np.argsort(self.log_weights)[:k]
        weights = np.exp(pf_core.normalize_log_weights(self.log_weights))
        donors = pf_core.systematic_resample(weights, self.rng)[
            self.rng.permutation(n)[:k]]
        self.bias[worst] = self.bias[donors]
        centre = np.asarray(z, dtype=np.float64) - pf_core.measured_bias(self.bias[worst])
        self.particles[worst] = pf_core.sample_gaussian(centre, S, k, self.rng)
        self.log_weights[worst] = np.log(np.mean(np.exp(self.log_weights)))
        self.log_weights = pf_core.normalize_log_weights(self.log_weights)
        self.reseeds += 1


class ParticleFilter(FusedFilter):
    """Causal particle filter with the learned models: ``ParticleFilter(models, cfg, rng)``."""

    causal = True
    config_class = ParticleFilterConfig
    core_class = ParticleFilterCore

    def __init__(self, models: EstimationModels, cfg: ParticleFilterConfig | None = None,
                 rng: np.random.Generator | None = None):
        """Build from models, settings and a generator.

        Args:
            models: a trained ``ModelSet``.
            cfg: settings (default: ``config_class()``).
            rng: random generator (default: ``np.random.default_rng(0)``).
        """
        self.models = models
        self.cfg = cfg or self.config_class()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.core = self.core_class(self.cfg, self.rng)
        self._connect()

    @classmethod
    def from_models(cls, models: EstimationModels, *, seed: int = 0, n_particles: int = 2000,
                    student_nu: float | None | str = "calibrated",
                    **options: Any) -> ParticleFilter:
        """Build with a seed, particle count, likelihood tail and fusion options.

        ``student_nu="calibrated"`` takes the tail fitted with the model set's calibration
        (the structural default 30 when the set has none); a number or None (Gaussian) overrides.
        """
        fusion = FusionConfig.from_options(fusion_config_for(models, "pf"), **options)
        if student_nu == "calibrated":
            student_nu = (calibration_entry(models, "pf") or {}).get("student_nu", 30.0)
        cfg = ParticleFilterConfig(fusion=fusion,
                                   n_particles=int(n_particles), student_nu=student_nu)
        return cls(models, cfg, np.random.default_rng(seed))
