"""Online fixed-lag smoother: `gtsam.IncrementalFixedLagSmoother` over the pose + bias chain.

Each step adds the new pose (and bias) variable with its measurement, motion-prior, bias-chain
(and, at step 0, glance) factors, updates iSAM2, and returns the newest pose's estimate with its
marginal covariance — a causal estimate. Variables older than the lag (seconds) are marginalised.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from hapticpose.estimation.envelope import pose_prior
from hapticpose.estimation.fusion import (
    EstimatorConfigError,
    FusionConfig,
    check_glance,
    fusion_config_for,
    pose_estimate,
    unwrap_near,
)
from hapticpose.estimation.online import EstimationModels, FusedFilter, OnlineCore
from hapticpose.factors.error_process import ar1_innovation
from hapticpose.factors.pose_factors import (
    StepInputs,
    bias_key,
    constant_key,
    glance_prior,
    pose_key,
    step_factors,
)


@dataclass(frozen=True)
class FixedLagConfig:
    """Fixed-lag smoother settings.

    Attributes:
        fusion: shared fusion config.
        lag_s: smoother lag, seconds (variables older than this are marginalised). Apart from
            the robust kernel the graph is linear-Gaussian, so the newest pose — all this
            smoother returns — is the same at any lag (marginalisation is exact); the lag only
            decides how many recent rows the kernel may re-weigh, and each second of it costs
            iSAM2 time. The default keeps about three nominal rows.
        relinearize_threshold: iSAM2 relinearisation threshold (the robust kernel is the only
            nonlinearity).
    """

    fusion: FusionConfig = field(default_factory=FusionConfig)
    lag_s: float = 0.3
    relinearize_threshold: float = 0.01

    def __post_init__(self) -> None:
        if self.lag_s <= 0:
            raise EstimatorConfigError(f"lag_s must be > 0, got {self.lag_s}")


class FixedLagCore(OnlineCore):
    """The fixed-lag smoother on arrays: one `step` per (z, R, delta, Q) — no learned models."""

    def __init__(self, cfg: FixedLagConfig):
        """Args: cfg: settings."""
        self.cfg = cfg
        #: (mean (3,), cov (3, 3)) prior on the first pose when neither a glance nor a
        #: measurement gives one
        self.pose_prior = pose_prior(None)
        self.reset(None)

    def reset(self, glance: np.ndarray | None = None,
              glance_cov: np.ndarray | None = None) -> None:
        """Start an episode, with the glance (3,) as a prior on the first pose when given.

        ``glance_cov`` (3, 3) is that prior's covariance (None: the fusion's glance covariance).
        """
        self.glance = check_glance(glance)
        self.glance_cov = self.cfg.fusion.prior_cov(glance_cov)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        params.relinearizeSkip = 1
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.cfg.lag_s, params)
        self.t = 0
        self.clock_s = 0.0
        self.mean: np.ndarray | None = None
        self.bias = np.zeros(3)
        self.last_z_theta: float | None = None
        self.prev_B: np.ndarray | None = None

    def step(self, z: np.ndarray, R: np.ndarray, delta: np.ndarray | None,
             Q: np.ndarray | None, gap: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Fuse one step.

        Args:
            z: (3,) measurement [x_mm, y_mm, θ_rad] (any θ branch), non-finite to skip it.
            R: (3, 3) critic covariance.
            delta: (3,) motion prior since the previous step (``None`` at step 0).
            Q: (3, 3) its covariance (already gap-inflated).
            gap: nominal steps since the previous step (≥ 1), for the bias chain.

        Returns:
            ``(mean (3,) θ wrapped, cov (3, 3))`` of the newest pose.
        """
        fusion = self.cfg.fusion
        t = self.t
        if t > 0 and (delta is None or Q is None):
            raise ValueError("delta and Q are required after the first step")
        z = np.array(z, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        finite = bool(np.isfinite(z).all() and np.isfinite(R).all())
        if finite:
            ref = self.last_z_theta if self.last_z_theta is not None else (
                self.glance[2] if self.glance is not None else z[2])
            z[2] = unwrap_near(z[2], ref)
            self.last_z_theta = float(z[2])
        else:
            z[:] = np.nan
            R = np.eye(3)
        prior = link = const_prior = None
        const = fusion.bias.enabled and fusion.bias.has_constant
        phi = np.ones(3)
        if fusion.bias.enabled:
            Bc, B, W = fusion.bias.split(R)
            if t == 0 and const:
                const_prior = Bc
            if not finite:  # the critic gave nothing: keep the bias process where it was
                B = self.prev_B if self.prev_B is not None else B
            if t == 0:
                prior = B
            else:
                phi = fusion.bias.phi(gap * fusion.default_dt_s)
                link = ar1_innovation(B, phi)
            self.prev_B = B
        else:
            W = R
        inputs = StepInputs(z=z, white_cov=W, bias_prior_cov=prior,
                            delta=None if t == 0 else np.asarray(delta, dtype=np.float64),
                            motion_cov=None if t == 0 else np.asarray(Q, dtype=np.float64),
                            bias_phi=phi, bias_link_cov=link,
                            constant_prior_cov=const_prior, with_constant=const)
        graph = step_factors(t, inputs, fusion.robust)
        if t == 0 and self.glance is not None:
            g = self.glance.copy()
            if finite:
                g[2] = unwrap_near(g[2], z[2])
            graph.add(glance_prior(g, self.glance_cov))
        values = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        if t == 0:
            if self.glance is not None:
                guess = self.glance.copy()
                if finite:
                    guess[2] = unwrap_near(guess[2], z[2])
            elif finite:
                guess = z.copy()
            else:  # nothing determines the first pose: the uninformed prior keeps iSAM2 solvable
                guess = np.array(self.pose_prior[0], dtype=np.float64)
                graph.add(glance_prior(guess, self.pose_prior[1]))
        else:
            guess = self.mean + inputs.delta
        self.clock_s += self.cfg.fusion.default_dt_s * (gap if t > 0 else 0.0)
        values.insert(pose_key(t), gtsam.Point3(*guess))
        stamps.insert((pose_key(t), self.clock_s))
        if fusion.bias.enabled:
            values.insert(bias_key(t), gtsam.Point3(*(self.bias * phi)))
            stamps.insert((bias_key(t), self.clock_s))
        if const:  # κ touches every step: keep it inside the lag window for the whole episode
            if t == 0:
                values.insert(constant_key(), gtsam.Point3(0.0, 0.0, 0.0))
            stamps.insert((constant_key(), self.clock_s))
        self.smoother.update(graph, values, stamps)
        mean = np.asarray(self.smoother.calculateEstimatePoint3(pose_key(t)), dtype=np.float64)
        cov = np.asarray(self.smoother.marginalCovariance(pose_key(t)), dtype=np.float64)
        if fusion.bias.enabled:
            self.bias = np.asarray(self.smoother.calculateEstimatePoint3(bias_key(t)))
        self.mean = mean
        self.t += 1
        return pose_estimate(mean, cov)


class FixedLagSmoother(FusedFilter):
    """Causal fixed-lag smoother with the learned models (``step`` per incoming sample)."""

    causal = True
    config_class = FixedLagConfig
    core_class = FixedLagCore

    @classmethod
    def from_models(cls, models: EstimationModels, *, seed: int = 0, lag_s: float = 0.3,
                    **options: Any) -> FixedLagSmoother:
        """Build with a lag (s) and fusion options; ``seed`` is unused (deterministic)."""
        del seed
        fusion = FusionConfig.from_options(fusion_config_for(models, "fixed-lag"), **options)
        return cls(models, FixedLagConfig(fusion=fusion,
                                          lag_s=float(lag_s)))
