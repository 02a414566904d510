"""What every probabilistic estimator shares: the fusion config and the per-episode model arrays.

The learned models are evaluated once per episode (``ModelSet.measure`` / ``ModelSet.motion``) and
turned here into the arrays the estimators fuse: measurements z (T, 3) with θ unwrapped, the
critic covariance split into bias and white parts, motion deltas and their covariances with time
gaps and missing values handled. Online estimators get theirs one step at a time from
`hapticpose.estimation.online_inputs`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.errors import HapticposeError
from hapticpose.estimation.contracts import EstimationModels
from hapticpose.estimation.residual_scale import ResidualScale, scaled_covariances
from hapticpose.factors.error_process import (
    BiasProcess,
    axis_scale_outer,
    gap_factors,
    nominal_dt,
    scale_axes,
)
from hapticpose.factors.pose_factors import RobustConfig


class EstimatorConfigError(HapticposeError, ValueError):
    """An estimator option is unknown or out of range."""


@dataclass(frozen=True)
class FusionConfig:
    """How measurements, motion prior, bias and glance are weighted (shared by all estimators).

    Attributes:
        bias: the measurement-bias process (ρ, τ).
        robust: robust kernel on the measurement (graph estimators; the particle filter uses a
            Student-t likelihood instead, see its own config).
        motion_scale: multiplies the motion-prior covariance Q, one factor or one per axis
            (x, y, θ) (applied as D Q D, D = diag(√scale)). The odometry error is correlated
            over steps, so a per-step Q that is right for one step is overconfident over the tens
            of steps an estimator integrates.
        measurement_scale: multiplies the critic covariance R before fusion, one factor or one
            per axis (D R D): the critic is calibrated for the observation model alone; fused
            over many steps its error is more persistent than the bias process assumes.

    The defaults are structural (no data behind them); a trained model set carries the values
    fitted on its own validation role (`hapticpose.estimation.calibration`), which
    `fusion_config_for` reads.
        residual_scale: the covariance's scale from the measurements' residuals against the
            estimate (`hapticpose.estimation.residual_scale`), or None (no scale).
        residual_scale_glance: the same for episodes started with the glance, where the error
            left is of another kind (the episode's offset is known); None: `residual_scale`.
        glance_sigma: (3,) standard deviation of the glance prior [mm, mm, rad].
        unknown_motion_sigma: (3,) per nominal step when the motion prior is missing (NaN) [mm,
            mm, rad].
        default_dt_s: nominal step when an episode has a single row.
        lookahead_s: the batch smoother's look-ahead, seconds: each row is estimated from the
            rows up to this long after it (`hapticpose.estimation.smoothers.lookahead`); None:
            from every row of the episode. The calibration sets it where the model is wrong at
            long range, so that a bounded look-ahead beats the whole episode on its episodes.
        use_start_prior: start an episode without the glance from the model set's start prior
            (`hapticpose.estimation.start_prior`) where it has one; False: from the first
            measurement alone.
    """

    bias: BiasProcess = field(default_factory=BiasProcess)
    robust: RobustConfig = field(default_factory=RobustConfig)
    motion_scale: float | tuple[float, float, float] = 1.0
    measurement_scale: float | tuple[float, float, float] = 1.0
    residual_scale: ResidualScale | None = None
    residual_scale_glance: ResidualScale | None = None
    glance_sigma: tuple[float, float, float] = (0.5, 0.5, 0.01)
    unknown_motion_sigma: tuple[float, float, float] = (5.0, 5.0, 0.1)
    default_dt_s: float = 0.11
    lookahead_s: float | None = None
    use_start_prior: bool = True

    def __post_init__(self) -> None:
        for name in ("motion_scale", "measurement_scale"):
            value = getattr(self, name)
            if np.shape(value) not in ((), (3,)) or not np.all(np.isfinite(value)) \
                    or np.min(value) <= 0:
                raise EstimatorConfigError(f"{name} must be > 0, one number or one per axis, "
                                           f"got {value!r}")
        for name in ("residual_scale", "residual_scale_glance"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, ResidualScale):
                try:
                    object.__setattr__(self, name, ResidualScale.from_dict(value))
                except (TypeError, ValueError) as exc:
                    raise EstimatorConfigError(f"{name}: {exc}") from None
        if min(self.glance_sigma) <= 0 or min(self.unknown_motion_sigma) <= 0:
            raise EstimatorConfigError("glance_sigma and unknown_motion_sigma must be > 0")
        if self.lookahead_s is not None and not (np.isfinite(self.lookahead_s)
                                                 and self.lookahead_s >= 0):
            raise EstimatorConfigError(f"lookahead_s must be >= 0 s or None, got "
                                       f"{self.lookahead_s!r}")

    def scale_measurement(self, R: np.ndarray) -> np.ndarray:
        """R (..., 3, 3) scaled by `measurement_scale` (D R D)."""
        if np.ndim(self.measurement_scale) == 0:
            return np.asarray(R) * self.measurement_scale
        return scale_axes(R, self.measurement_scale)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able parameters (the form a model set's calibration stores)."""
        def plain(v: Any) -> Any:
            return [float(x) for x in v] if np.ndim(v) else float(v)

        out: dict[str, Any] = {"bias_fraction": plain(self.bias.fraction),
                               "bias_constant_fraction": plain(self.bias.constant_fraction),
                               "bias_tau_s": plain(self.bias.tau_s),
                               "motion_scale": plain(self.motion_scale),
                               "measurement_scale": plain(self.measurement_scale)}
        for name in ("residual_scale", "residual_scale_glance"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name).to_dict()
        if self.lookahead_s is not None:
            out["lookahead_s"] = float(self.lookahead_s)
        return out

    def scale_for(self, glance: bool) -> ResidualScale | None:
        """The residual scale of an episode started with (``True``) or without the glance."""
        if glance and self.residual_scale_glance is not None:
            return self.residual_scale_glance
        return self.residual_scale

    @classmethod
    def from_dict(cls, values: dict[str, Any], base: FusionConfig | None = None
                  ) -> FusionConfig:
        """Inverse of `to_dict` (lists become per-axis tuples); unknown keys are an error."""
        def tup(v: Any) -> Any:
            if isinstance(v, dict):  # a residual scale: parsed in __post_init__
                return v
            return tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else float(v)

        return cls.from_options(base, **{k: tup(v) for k, v in values.items()})

    def scale_motion(self, Q: np.ndarray) -> np.ndarray:
        """Q (..., 3, 3) scaled by `motion_scale` (D Q D)."""
        return np.asarray(Q) * self._motion_scale_outer

    @functools.cached_property
    def _motion_scale_outer(self) -> np.ndarray:
        """(3, 3) d dᵀ, d = √motion_scale: computed once, as the online filters scale every step."""
        outer = axis_scale_outer(self.motion_scale)
        outer.flags.writeable = False
        return outer

    @functools.cached_property
    def unknown_motion_cov(self) -> np.ndarray:
        """(3, 3) covariance of one nominal step without a motion prior (read-only)."""
        cov = np.diag(np.square(self.unknown_motion_sigma))
        cov.flags.writeable = False
        return cov

    @property
    def glance_cov(self) -> np.ndarray:
        """(3, 3) covariance of the glance prior."""
        return np.diag(np.square(self.glance_sigma))

    def prior_cov(self, glance_cov: np.ndarray | None = None) -> np.ndarray:
        """(3, 3) covariance of a prior on the first pose: ``glance_cov``, else the glance's."""
        return self.glance_cov if glance_cov is None else np.asarray(glance_cov, np.float64)

    @classmethod
    def from_options(cls, base: FusionConfig | None = None, **options: Any) -> FusionConfig:
        """Build from flat keyword options; unknown names raise a clear error.

        Names: ``bias_fraction``, ``bias_constant_fraction``, ``bias_tau_s``,
        ``robust_kernel``, ``robust_threshold``, or any field name.
        """
        cfg = base or cls()
        bias_kw = {k[len("bias_"):]: options.pop(k) for k in list(options)
                   if k in ("bias_fraction", "bias_constant_fraction", "bias_tau_s",
                            "bias_max_gap_factor")}
        robust_kw = {k[len("robust_"):]: options.pop(k) for k in list(options)
                     if k in ("robust_kernel", "robust_threshold")}
        names = {f.name for f in fields(cls)}
        unknown = set(options) - names
        if unknown:
            raise EstimatorConfigError(f"unknown estimator option(s): {', '.join(sorted(unknown))}")
        try:
            if bias_kw:
                options["bias"] = replace(cfg.bias, **bias_kw)
            if robust_kw:
                options["robust"] = replace(cfg.robust, **robust_kw)
            return replace(cfg, **options)
        except ValueError as exc:
            raise EstimatorConfigError(str(exc)) from exc


class UncalibratedWarning(UserWarning):
    """A model set without a fitted calibration: the estimators use structural defaults."""


def calibration_entry(models: EstimationModels, estimator: str) -> dict[str, Any] | None:
    """The model set's calibration entry for ``estimator`` (None: the set has none)."""
    calibration = getattr(models, "calibration", None) or {}
    entries = calibration.get("estimators", {})
    if not isinstance(entries, dict):
        raise EstimatorConfigError(f"calibration: 'estimators' must be an object, got "
                                   f"{type(entries).__name__}")
    entry = entries.get(estimator)
    if entry is not None and not isinstance(entry, dict):
        raise EstimatorConfigError(f"calibration of {estimator!r}: must be an object, got "
                                   f"{type(entry).__name__}")
    return entry


def fusion_config_for(models: EstimationModels, estimator: str) -> FusionConfig:
    """The fusion parameters a model set's calibration holds for ``estimator``.

    Args:
        models: a ``ModelSet`` (its ``calibration`` dict, or None).
        estimator: registry name (``pf``, ``fixed-lag``, ``ukf``, ``smoother``).

    Returns:
        The calibrated config, or the structural defaults with an `UncalibratedWarning` when the
        set has no calibration for that estimator (run ``hapticpose calibrate`` on it).
    """
    import warnings

    entry = calibration_entry(models, estimator)
    if entry is None:
        warnings.warn(f"this model set has no calibration for the {estimator!r} estimator: "
                      f"using uncalibrated defaults (run `hapticpose calibrate`)",
                      UncalibratedWarning, stacklevel=2)
        return FusionConfig()
    try:
        return FusionConfig.from_dict(entry["fusion"])
    except (KeyError, TypeError, ValueError) as exc:
        raise EstimatorConfigError(f"calibration of {estimator!r}: {exc}") from None


def _check(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(arr, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def unwrap_near(theta: float, reference: float) -> float:
    """``theta`` moved by a multiple of 2π to within π of ``reference``."""
    return float(reference + wrap_angle(theta - reference))


def unwrap_measurements(z: np.ndarray) -> np.ndarray:
    """Z (T, 3) with θ unwrapped along the finite rows (non-finite rows are kept as they are)."""
    z = np.array(z, dtype=np.float64)
    ok = np.isfinite(z).all(axis=1)
    if ok.any():
        z[ok, 2] = np.unwrap(z[ok, 2])
    return z


@dataclass(frozen=True)
class EpisodeArrays:
    """The fused problem of one episode, in graph units (mm, mm, rad; θ unwrapped).

    Attributes:
        z: (T, 3) measurements; rows with a non-finite entry are missing.
        R: (T, 3, 3) critic covariance (scaled).
        delta: (T-1, 3) motion prior; rows without a prior are zero.
        Q: (T-1, 3, 3) its covariance (scaled, inflated over time gaps and missing rows).
        gaps: (T-1,) how many nominal steps each interval spans (≥ 1).
        dt_s: nominal step, seconds.
        gated: (T,) bool rows the gate flagged (`hapticpose.estimation.gating`), or None.
        spread: (T,) Γ's members' position spread [mm] (`ModelSet.member_spread`), read only
            on the rows with a measurement (`scaled_covariances`); None unless the residual
            scale reads it.
    """

    z: np.ndarray
    R: np.ndarray
    delta: np.ndarray
    Q: np.ndarray
    gaps: np.ndarray
    dt_s: float
    gated: np.ndarray | None = None
    spread: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.z.shape[0])


def head_rows(arrays: EpisodeArrays, n: int) -> EpisodeArrays:
    """The first ``n`` (≥ 1) rows of an episode's arrays."""
    if not 1 <= n <= len(arrays):
        raise ValueError(f"head_rows: need 1 <= n <= {len(arrays)}, got {n}")
    return replace(arrays, z=arrays.z[:n], R=arrays.R[:n], delta=arrays.delta[:n - 1],
                   Q=arrays.Q[:n - 1], gaps=arrays.gaps[:n - 1],
                   gated=None if arrays.gated is None else arrays.gated[:n],
                   spread=None if arrays.spread is None else arrays.spread[:n])


def prepare_arrays(z: np.ndarray, R: np.ndarray, delta: np.ndarray, Q: np.ndarray,
                   time_s: np.ndarray, cfg: FusionConfig) -> EpisodeArrays:
    """Check, unwrap, scale and gap-correct raw per-episode model outputs.

    Args:
        z: (T, 3) measurements [x_mm, y_mm, θ_rad].
        R: (T, 3, 3) critic covariances.
        delta: (T-1, 3) motion prior, world frame.
        Q: (T-1, 3, 3) its covariance.
        time_s: (T,) step times, seconds.
        cfg: fusion config.
    """
    z = _check("z", z, (np.shape(z)[0], 3))
    T = z.shape[0]
    R = _check("R", R, (T, 3, 3)).copy()
    delta = _check("delta", delta, (max(T - 1, 0), 3)).copy()
    Q = _check("Q", Q, (max(T - 1, 0), 3, 3)).copy()
    time_s = _check("time", time_s, (T,))
    bad_R = ~np.isfinite(R).all(axis=(1, 2))
    z = unwrap_measurements(z)
    z[bad_R] = np.nan
    if bad_R.all():
        R[:] = np.eye(3)
    elif bad_R.any():  # carry the nearest earlier critic output (the first one at the start)
        good = np.flatnonzero(~bad_R)
        src = good[np.clip(np.searchsorted(good, np.arange(T), side="right") - 1, 0, None)]
        R = R[src]
    R = cfg.scale_measurement(R)
    dt = nominal_dt(time_s, cfg.default_dt_s)
    gaps = gap_factors(np.diff(time_s), dt, cfg.bias.max_gap_factor)
    bad_d = ~(np.isfinite(delta).all(axis=1) & np.isfinite(Q).all(axis=(1, 2)))
    delta[bad_d] = 0.0
    delta[:, 2] = wrap_angle(delta[:, 2])
    Q[bad_d] = np.diag(np.square(cfg.unknown_motion_sigma))
    Q = cfg.scale_motion(Q) * gaps[:, None, None]
    return EpisodeArrays(z=z, R=R, delta=delta, Q=Q, gaps=gaps, dt_s=dt)


def model_arrays(models: EstimationModels, episode: Episode, glance: np.ndarray | None,
                 cfg: FusionConfig) -> EpisodeArrays:
    """Evaluate the learned models on a whole episode in one batch and prepare the arrays.

    Rows the gate flags (`hapticpose.estimation.gating`) are kept out of the models: the
    measurement of every window that contains one is missing, and the motion prior bridges them
    (`gating.MotionBridges`): the step into a gated row is missing, the step into the next usable
    row sums the run's steps over rows interpolated between the usable rows on either side.
    ``gated`` of the result says which rows were flagged.

    Args:
        models: a `hapticpose.estimation.models.ModelSet`.
        episode: the episode (its pose is not used).
        glance: (3,) true pose of row 0, passed to the models only when their feature set uses it.
        cfg: fusion config.
    """
    from hapticpose.estimation import gating
    from hapticpose.estimation.envelope import envelope_of

    g = glance if getattr(models.feature_set, "glance", False) else None
    envelope = envelope_of(models)
    gate = gating.gate_episode(episode.features, episode.action, episode.time, envelope,
                               gating.gate_config_for(models))
    features = gating.sanitized(episode.features, gate.row_bad)
    z, R = models.measure(features, g)
    scale = cfg.scale_for(glance is not None)
    spread = models.member_spread(features, g) if scale is not None and scale.uses_spread \
        else None
    if gate.gated.any():
        z, R = np.array(z, dtype=np.float64), np.array(R, dtype=np.float64)
        meas = gating.affected(gate.row_bad, int(models.window))
        z[meas], R[meas] = np.nan, np.nan
        delta, Q = _bridged_motion(models, features, episode.action, gate, g, envelope)
    elif len(episode) > 1:
        delta, Q = models.motion(features, episode.action, g)
    else:
        delta, Q = np.zeros((0, 3)), np.zeros((0, 3, 3))
    return replace(prepare_arrays(z, R, delta, Q, episode.time, cfg), gated=gate.gated,
                   spread=spread)


def _bridged_motion(models: EstimationModels, features: np.ndarray, action: np.ndarray,
                    gate: Any, glance: np.ndarray | None, envelope: Any
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(delta (T−1, 3), Q (T−1, 3, 3)) of an episode with gated rows (`gating.MotionBridges`).

    ``features`` already `gating.sanitized`.

    A missing step is zero-mean with the training distribution of one step of pose change
    (``envelope.pose_step_cov``), or NaN for `prepare_arrays`' unknown motion without an envelope.
    """
    from hapticpose.estimation import gating

    bridges = gating.motion_bridges(gate.row_bad, gate.action_bad)
    delta, Q = models.motion(bridges.features(features),
                             gating.sanitized_action(action, gate.action_bad), glance)
    delta, Q = bridges.summed(delta, Q)
    if envelope is None:
        delta[bridges.missing] = np.nan
    else:
        delta[bridges.missing], Q[bridges.missing] = 0.0, envelope.pose_step_cov
    return delta, Q


def check_glance(glance: np.ndarray | None) -> np.ndarray | None:
    """Validate an optional (3,) glance."""
    if glance is None:
        return None
    glance = np.asarray(glance, dtype=np.float64)
    if glance.shape != (3,) or not np.isfinite(glance).all():
        raise ValueError(f"glance must be a finite (3,) pose, got shape {glance.shape}")
    return glance


def pose_estimate(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step's output: a copy of the (3,) mean with θ wrapped, the (3, 3) cov symmetrised."""
    out = np.array(mean, dtype=np.float64)
    out[2] = wrap_angle(out[2])
    cov = np.asarray(cov, dtype=np.float64)
    return out, 0.5 * (cov + cov.T)


def wrap_trajectory_mean(mean: np.ndarray) -> np.ndarray:
    """(T, 3) with θ wrapped to [-π, π)."""
    mean = np.array(mean, dtype=np.float64)
    mean[:, 2] = wrap_angle(mean[:, 2])
    return mean


def residual_scaled(arrays: EpisodeArrays, mean: np.ndarray, cov: np.ndarray, cfg: FusionConfig,
                    *, glance: bool, two_sided: bool) -> np.ndarray:
    """An episode's (T, 3, 3) covariances under the residual scale of its glance mode.

    The rows are timed in the cores' clock (gaps of the nominal ``cfg.default_dt_s``), as the
    online step sees them; ``cov`` itself when the config has no scale.
    """
    dt_s = np.r_[0.0, arrays.gaps] * cfg.default_dt_s
    return scaled_covariances(cfg.scale_for(glance), arrays.z, arrays.R, mean, cov, dt_s,
                              two_sided=two_sided, spread=arrays.spread)


def run_causal(core: Any, arrays: EpisodeArrays,
               after_step: Callable[[int], None] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Run an online core (``step(z, R, delta, Q, gap)``) over an episode's batch arrays.

    The batch model outputs are causal (row t uses rows ≤ t), so this gives the same estimates as
    feeding the samples one by one through the filter's ``step`` — only without a learned-model
    call per step. ``after_step(t)``, when given, runs after row t's step (to read more of the
    core's state than its mean and covariance).

    Returns:
        ``(mean (T, 3) θ wrapped, cov (T, 3, 3))``.
    """
    T = len(arrays)
    mean = np.empty((T, 3))
    cov = np.empty((T, 3, 3))
    for t in range(T):
        if t == 0:
            mean[t], cov[t] = core.step(arrays.z[0], arrays.R[0], None, None, 1.0)
        else:
            mean[t], cov[t] = core.step(arrays.z[t], arrays.R[t], arrays.delta[t - 1],
                                        arrays.Q[t - 1], float(arrays.gaps[t - 1]))
        if after_step is not None:
            after_step(t)
    return wrap_trajectory_mean(mean), cov
