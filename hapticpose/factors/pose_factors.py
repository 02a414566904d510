"""Factors of the pose graph, built from arrays: learned measurement, motion prior, glance, bias.

Variables (all `gtsam.Point3` = ``[x_mm, y_mm, θ_rad]`` with θ unwrapped along the episode):
``s_t`` the object pose, and, when the bias model is on, ``c_t = −b_t`` the negated measurement
bias. Both learned models are additive in the world frame (the observation error, and the motion
prior's ``s_{t+1} − s_t``), so R² × S¹ with an unwrapped angle is exact and every factor is a
GTSAM built-in (`PriorFactorPoint3`, `BetweenFactorPoint3`) with a per-step full covariance:

- measurement ``z_t = s_t + b_t + v_t``: ``BetweenFactorPoint3(c_t, s_t, z_t)`` (s − c = z), noise
  W_t (the white part of the critic covariance) under a robust kernel; without a bias state it is
  ``PriorFactorPoint3(s_t, z_t)`` with the whole critic covariance;
- motion prior: ``BetweenFactorPoint3(s_t, s_{t+1}, Δ_t)`` with the transition uncertainty Q_t;
- bias chain (exact AR(1), see `hapticpose.factors.error_process`): zero-mean
  ``PriorFactorPoint3(c_0)`` and, per step, the linear factor ``c_{t+1} − φ c_t = 0`` — a
  GTSAM `JacobianFactor` inside a `LinearContainerFactor` (C++; exact for vector variables,
  linearised at 0), because no built-in nonlinear factor scales a neighbour by φ;
- glance: ``PriorFactorPoint3(s_0, glance)``.

No Python `CustomFactor` is needed: nothing here must be relinearised through a learned model.
(Since c = −b, the AR(1) chain on c is the same chain as on b.)
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from hapticpose.factors.noise import gaussian, robust, symmetric_pd

_ZERO3 = np.zeros(3)
_UNIT3 = gtsam.noiseModel.Unit.Create(3)


def constant_key() -> int:
    """GTSAM key of the episode-constant (negated) bias κ."""
    return gtsam.symbol("k", 0)


def pose_key(t: int) -> int:
    """GTSAM key of the pose at step ``t``."""
    return gtsam.symbol("s", t)


def bias_key(t: int) -> int:
    """GTSAM key of the negated bias at step ``t``."""
    return gtsam.symbol("c", t)


@dataclass(frozen=True)
class RobustConfig:
    """Robust kernel on the measurement factor.

    Attributes:
        kernel: ``huber``, ``cauchy`` or ``none``.
        threshold: kernel parameter in σ of the whitened residual.
    """

    kernel: str = "huber"
    threshold: float = 3.0


def measurement_factor(t: int, z: np.ndarray, cov: np.ndarray, *, with_bias: bool,
                       robust_cfg: RobustConfig, conditioned: bool = False
                       ) -> gtsam.NonlinearFactor:
    """The learned measurement of step ``t``.

    Args:
        t: step index.
        z: (3,) measured pose (θ already unwrapped to the graph's branch).
        cov: (3, 3) its white-noise covariance.
        with_bias: whether ``c_t`` exists.
        robust_cfg: the robust kernel.
        conditioned: ``cov`` already came out of `symmetric_pd`.
    """
    noise = robust(gaussian(cov, conditioned=conditioned), robust_cfg.kernel,
                   robust_cfg.threshold)
    z = np.asarray(z, dtype=np.float64)
    if with_bias:
        return gtsam.BetweenFactorPoint3(bias_key(t), pose_key(t), z, noise)
    return gtsam.PriorFactorPoint3(pose_key(t), z, noise)


def motion_factor(t: int, delta: np.ndarray, cov: np.ndarray, *, conditioned: bool = False
                  ) -> gtsam.NonlinearFactor:
    """The learned motion prior from step ``t`` to ``t + 1``: (3,) delta, (3, 3) covariance."""
    return gtsam.BetweenFactorPoint3(pose_key(t), pose_key(t + 1),
                                     np.asarray(delta, dtype=np.float64),
                                     gaussian(cov, conditioned=conditioned))


def glance_prior(glance: np.ndarray, cov: np.ndarray, t: int = 0) -> gtsam.NonlinearFactor:
    """The initial glance as a prior on ``s_t``: (3,) pose, (3, 3) covariance."""
    return gtsam.PriorFactorPoint3(pose_key(t), np.asarray(glance, dtype=np.float64),
                                   gaussian(cov))


def bias_prior(t: int, cov: np.ndarray, with_constant: bool = False, *,
               conditioned: bool = False) -> gtsam.NonlinearFactor:
    """Start of the bias chain: ``c_t ~ N(0, cov)``.

    With the constant component κ it is ``c_t − κ ~ N(0, cov)`` (c is then the total negated
    bias).
    """
    if not with_constant:
        return gtsam.PriorFactorPoint3(bias_key(t), _ZERO3,
                                       gaussian(cov, conditioned=conditioned))
    W = whitening(cov, conditioned=conditioned)
    lin = gtsam.JacobianFactor(bias_key(t), W, constant_key(), -W, _ZERO3, _UNIT3)
    return gtsam.LinearContainerFactor(lin, _zero_values(bias_key(t), constant_key()))


def constant_prior(cov: np.ndarray, *, conditioned: bool = False) -> gtsam.NonlinearFactor:
    """Zero-mean prior of the episode-constant bias κ: (3, 3) covariance."""
    return gtsam.PriorFactorPoint3(constant_key(), _ZERO3, gaussian(cov, conditioned=conditioned))


def _zero_values(*keys: int) -> gtsam.Values:
    point = gtsam.Values()
    for k in keys:
        point.insert(k, gtsam.Point3(0.0, 0.0, 0.0))
    return point


def whitening(cov: np.ndarray, *, conditioned: bool = False) -> np.ndarray:
    """(3, 3) matrix W with W cov Wᵀ = I (GTSAM's square-root information of ``cov``).

    A linear factor with a full covariance is written whitened, on a unit noise model: the
    wrapped `JacobianFactor` takes diagonal noise models only.
    """
    return np.asarray(gaussian(cov, conditioned=conditioned).R(), dtype=np.float64)


def bias_link(t: int, phi: np.ndarray, cov: np.ndarray, with_constant: bool = False, *,
              conditioned: bool = False) -> gtsam.NonlinearFactor:
    """AR(1) link ``c_{t+1} − Φ c_t ~ N(0, cov)`` between steps ``t`` and ``t + 1``.

    With the constant component: ``c_{t+1} − Φ c_t − (I − Φ) κ ~ N(0, cov)``.

    Args:
        t: step index of the older variable.
        phi: (3,) per-axis coefficients Φ = diag(φ) of the interval, in (0, 1].
        cov: (3, 3) innovation covariance.
        with_constant: whether κ exists.
        conditioned: ``cov`` already came out of `symmetric_pd`.
    """
    W = whitening(cov, conditioned=conditioned)
    phi = np.asarray(phi, dtype=np.float64)
    if with_constant:
        lin = gtsam.JacobianFactor(bias_key(t), -W * phi[None, :], bias_key(t + 1), W,
                                   constant_key(), -W * (1.0 - phi)[None, :], _ZERO3, _UNIT3)
        keys = (bias_key(t), bias_key(t + 1), constant_key())
    else:
        lin = gtsam.JacobianFactor(bias_key(t), -W * phi[None, :], bias_key(t + 1), W,
                                   _ZERO3, _UNIT3)
        keys = (bias_key(t), bias_key(t + 1))
    return gtsam.LinearContainerFactor(lin, _zero_values(*keys))


@dataclass(frozen=True)
class StepInputs:
    """Everything the graph needs about one step (arrays in graph units, θ unwrapped).

    Attributes:
        z: (3,) measurement, or non-finite to skip it (a NaN sample).
        white_cov: (3, 3) white measurement covariance.
        bias_prior_cov: (3, 3) prior of the bias at step 0 (``None`` without a bias state).
        delta: (3,) motion prior from the previous step (``None`` at step 0).
        motion_cov: (3, 3) its covariance.
        bias_phi: (3,) per-axis AR(1) coefficients of the bias link from the previous step.
        bias_link_cov: (3, 3) its innovation covariance (``None`` without a bias state).
        constant_prior_cov: (3, 3) prior of the episode-constant bias κ, given at step 0 when
            it is modelled (``None`` otherwise).
        with_constant: whether κ exists (every bias factor then involves it).
        conditioned: every covariance already came out of `symmetric_pd` (the batch smoother
            conditions a whole episode's in one call); otherwise `step_factors` does it.
    """

    z: np.ndarray
    white_cov: np.ndarray
    bias_prior_cov: np.ndarray | None = None
    delta: np.ndarray | None = None
    motion_cov: np.ndarray | None = None
    bias_phi: np.ndarray = field(default_factory=lambda: np.ones(3))
    bias_link_cov: np.ndarray | None = None
    constant_prior_cov: np.ndarray | None = None
    with_constant: bool = False
    conditioned: bool = False

    @property
    def with_bias(self) -> bool:
        """Whether the step has a bias variable."""
        return self.bias_prior_cov is not None or self.bias_link_cov is not None


#: The `StepInputs` fields that hold a covariance.
COVARIANCE_FIELDS: tuple[str, ...] = ("white_cov", "bias_prior_cov", "motion_cov",
                                      "bias_link_cov", "constant_prior_cov")


def conditioned(inputs: StepInputs) -> StepInputs:
    """The step's covariances passed through `symmetric_pd` together (one batched call)."""
    if inputs.conditioned:
        return inputs
    names = [n for n in COVARIANCE_FIELDS if getattr(inputs, n) is not None]
    stacked = symmetric_pd(np.stack([np.asarray(getattr(inputs, n), dtype=np.float64)
                                     for n in names]))
    return replace(inputs, conditioned=True, **dict(zip(names, stacked, strict=True)))


def step_factors(t: int, inputs: StepInputs, robust_cfg: RobustConfig
                 ) -> gtsam.NonlinearFactorGraph:
    """The factors that step ``t`` adds to the graph (used by the batch and fixed-lag smoothers)."""
    inputs = conditioned(inputs)
    graph = gtsam.NonlinearFactorGraph()
    with_bias = inputs.with_bias
    if t > 0:
        graph.add(motion_factor(t - 1, inputs.delta, inputs.motion_cov, conditioned=True))
        if with_bias:
            graph.add(bias_link(t - 1, inputs.bias_phi, inputs.bias_link_cov,
                                inputs.with_constant, conditioned=True))
    elif with_bias:
        graph.add(bias_prior(t, inputs.bias_prior_cov, inputs.with_constant, conditioned=True))
        if inputs.with_constant:
            graph.add(constant_prior(inputs.constant_prior_cov, conditioned=True))
    if np.isfinite(inputs.z).all():
        graph.add(measurement_factor(t, inputs.z, inputs.white_cov, with_bias=with_bias,
                                     robust_cfg=robust_cfg, conditioned=True))
    return graph
