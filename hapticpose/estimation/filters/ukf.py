"""Unscented Kalman filter baseline (filterpy) with the same learned models and bias state.

State [s, b] (6,) with the AR(1) bias (or s (3,) alone when the bias is off); the motion prior
drives s, the measurement is z = s + b + v. Gaussian throughout (no robust kernel): the baseline
the particle filter and the smoothers are compared with. θ residuals and means are wrapped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as _FilterpyUKF

from hapticpose.data.episode import wrap_angle
from hapticpose.estimation.envelope import pose_prior
from hapticpose.estimation.fusion import (
    FusionConfig,
    check_glance,
    fusion_config_for,
    pose_estimate,
)
from hapticpose.estimation.online import EstimationModels, FusedFilter, OnlineCore


@dataclass(frozen=True)
class UKFConfig:
    """UKF settings: fusion config and the Merwe sigma-point parameters."""

    fusion: FusionConfig = field(default_factory=FusionConfig)
    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0


def _residual_theta_at(index: int):  # noqa: ANN202
    def residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = np.asarray(a, dtype=np.float64) - b
        d[index] = wrap_angle(d[index])
        return d
    return residual


def _state_mean(n: int):  # noqa: ANN202
    def mean_fn(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
        x = Wm @ sigmas
        x[2] = np.arctan2(Wm @ np.sin(sigmas[:, 2]), Wm @ np.cos(sigmas[:, 2]))
        return x
    return mean_fn


class UKFCore(OnlineCore):
    """The UKF on arrays: one `step` per (z, R, delta, Q).

    State: the pose (3,), then the AR(1) bias (3,) and the episode-constant bias (3,) when they
    are modelled.
    """

    def __init__(self, cfg: UKFConfig):
        """Args: cfg: settings."""
        self.cfg = cfg
        bias = cfg.fusion.bias
        self.bias_dim = (3 if bias.enabled else 0) + (3 if bias.enabled and bias.has_constant
                                                       else 0)
        self.dim = 3 + self.bias_dim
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
        self.posterior_start = self.glance is not None and glance_cov is not None
        pts = MerweScaledSigmaPoints(self.dim, self.cfg.alpha, self.cfg.beta, self.cfg.kappa,
                                     subtract=_residual_theta_at(2))
        self.ukf = _FilterpyUKF(dim_x=self.dim, dim_z=3, dt=1.0, hx=self._hx, fx=self._fx,
                                points=pts, residual_x=_residual_theta_at(2),
                                residual_z=_residual_theta_at(2), x_mean_fn=_state_mean(self.dim),
                                z_mean_fn=_state_mean(3))
        self.started = False
        self._delta = np.zeros(3)
        self._phi = np.ones(self.bias_dim)
        self._B: np.ndarray | None = None

    def _fx(self, x: np.ndarray, dt: float) -> np.ndarray:
        out = np.array(x, dtype=np.float64)
        out[:3] += self._delta
        out[2] = wrap_angle(out[2])
        out[3:] *= self._phi
        return out

    def _hx(self, x: np.ndarray) -> np.ndarray:
        z = np.array(x[:3], dtype=np.float64)
        for k in range(3, self.dim, 3):
            z += x[k:k + 3]
        z[2] = wrap_angle(z[2])
        return z

    def _bias_cov(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stationary bias-state covariance (d, d), white covariance (3, 3))."""
        bias = self.cfg.fusion.bias
        if not bias.enabled:
            return np.zeros((0, 0)), R
        Bc, Ba, W = bias.split(R)
        B = np.zeros((self.bias_dim, self.bias_dim))
        B[:3, :3] = Ba
        if self.bias_dim == 6:
            B[3:, 3:] = Bc
        return B, W

    def step(self, z: np.ndarray, R: np.ndarray, delta: np.ndarray | None,
             Q: np.ndarray | None, gap: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Fuse one step; returns ``(mean (3,), cov (3, 3))`` of the pose."""
        fusion = self.cfg.fusion
        z = np.asarray(z, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        finite = bool(np.isfinite(z).all() and np.isfinite(R).all())
        if finite:
            B, W = self._bias_cov(R)
        else:
            B, W = (self._B if self._B is not None else np.zeros((self.bias_dim,) * 2)), None
        if not self.started:
            if self.glance is None and not finite:  # nothing to start from yet
                return self.pose_prior[0].copy(), self.pose_prior[1].copy()
            x = np.zeros(self.dim)
            P = np.zeros((self.dim, self.dim))
            P[3:, 3:] = B
            if self.posterior_start and finite:
                # a prior of its own covariance (the start prior, some axes maybe diffuse):
                # the exact linear update by the first measurement, as for a flat prior below
                # (information form: an axis of a diffuse prior stays exact)
                x[:3], P[:3, :3] = self.glance, self.glance_cov
                H = np.tile(np.eye(3), (1, self.dim // 3))
                W_inv = np.linalg.inv(W)
                P = np.linalg.inv(np.linalg.inv(P) + H.T @ W_inv @ H)
                P = 0.5 * (P + P.T)
                innovation = z - H @ x
                innovation[2] = wrap_angle(innovation[2])
                x = x + P @ H.T @ W_inv @ innovation
            elif self.glance is not None:
                x[:3], P[:3, :3] = self.glance, self.glance_cov
            else:  # exact posterior of a flat pose prior after the first measurement
                x[:3] = z
                P[:3, :3] = R
                for k in range(3, self.dim, 3):
                    P[:3, k:k + 3] = P[k:k + 3, :3] = -B[k - 3:k, k - 3:k]
            self.ukf.x, self.ukf.P = x, P
            self.started = True
            skip_update = self.glance is None or (self.posterior_start and finite)
            if not skip_update:  # filterpy's update needs the sigma points a predict makes
                self._delta, self._phi = np.zeros(3), np.ones(self.bias_dim)
                self.ukf.Q = np.zeros((self.dim, self.dim))
                self.ukf.predict()
        else:
            self._delta = np.asarray(delta, dtype=np.float64)
            Qx = np.zeros((self.dim, self.dim))
            Qx[:3, :3] = Q
            if self.bias_dim:
                phi = fusion.bias.phi(gap * fusion.default_dt_s)
                self._phi = np.concatenate([phi, np.ones(self.bias_dim - 3)])
                Qx[3:, 3:] = (1.0 - self._phi[:, None] * self._phi[None, :]) * B
            self.ukf.Q = Qx
            self.ukf.predict()
            skip_update = False
        self._B = B
        if finite and not skip_update:
            self.ukf.update(z, R=W)
        return pose_estimate(self.ukf.x[:3], self.ukf.P[:3, :3])


class UnscentedKalmanFilter(FusedFilter):
    """Causal UKF baseline with the learned models."""

    causal = True
    config_class = UKFConfig
    core_class = UKFCore

    @classmethod
    def from_models(cls, models: EstimationModels, *, seed: int = 0, **options: Any
                    ) -> UnscentedKalmanFilter:
        """Build with fusion options; ``seed`` is unused (deterministic)."""
        del seed
        fusion = FusionConfig.from_options(fusion_config_for(models, "ukf"), **options)
        return cls(models, UKFConfig(fusion=fusion))
