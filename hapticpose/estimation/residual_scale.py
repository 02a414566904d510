"""The residual scale: how far the measurements sit from the fused estimate.

That distance is read back into the estimate's covariance.

A linear-Gaussian fusion's covariance does not depend on the data: it is the same whether Γ and
the motion prior agree or pull apart. The error left after fusion is mostly the observation
model's slowly varying bias, and the one place that bias shows is the measurements' residual
against the estimate. The residual scale treats the whole noise model as known up to a slowly
varying factor λ per axis and estimates it from the recent residuals (a discounted
method-of-moments estimate, as in innovation-based adaptive Kalman filtering):

    ε²_{t,a} = wrap(z_{t,a} − x̂_{t,a})² / R_{t,aa}                 (normalised residual)
    S_{t,a} = Σ_s w_{ts,a} ε²_{s,a},  W_{t,a} = Σ_s w_{ts,a},  w_{ts,a} = e^{−|t_t − t_s| / τ_a}
    λ_{t,a} = exp(c_a + b_a · log((1 + S_{t,a}) / (1 + W_{t,a})))

over the rows s with a measurement: s ≤ t for the causal estimators, every row for the
smoother. The estimate's covariance becomes D P D, D = diag(√λ); the mean is unchanged (scaling
every noise covariance by one factor leaves a Kalman mean as it is). ``(τ, c, b)`` per axis are
fitted with the rest of the calibration, on the validation role (`fit_residual_scale` in
`hapticpose.estimation.calibration`). A missing or gated measurement adds nothing: the sums
decay and λ drifts back to its prior value e^{c}.

Where Γ is an ensemble the law may also read how far its members disagree on the position,
s_t = σ_x + σ_y over the members (mm; `ModelSet.member_spread`), discounted the same way with
its own time constant:

    log λ_{t,a} = c_a + b_a · log((1 + S_{t,a}) / (1 + W_{t,a}))
                      + b^s_a · log((s_ref + S^s_{t,a}) / (1 + W^s_{t,a}))

The residuals see the error the fusion leaves where Γ and the motion prior disagree; the members'
disagreement sees windows unlike those Γ was fitted on, which is where a whole episode's offset
is large. ``b^s = 0`` (every set without the term) is the law above.

Shapes: one episode's rows are ``(T, 3)``; the calibration's stacked rows pass ``(T, n)``
columns to the same `discounted_sums`; the members' spread of an episode is ``(T,)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hapticpose.data.episode import wrap_angle

__all__ = ["ResidualScale", "ResidualScaleState", "discounted_sums", "normalised_residuals",
           "residual_feature", "scale_covariances", "scaled_covariances", "spread_feature"]


def _triple(name: str, value: Any) -> tuple[float, float, float]:
    """One finite number or three (one per axis) → a (3,) tuple; anything else is an error."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.shape not in ((), (1,), (3,)) or not np.isfinite(arr).all():
        raise ValueError(f"residual_scale.{name} must be one finite number or one per axis, "
                         f"got {value!r}")
    return tuple(float(v) for v in np.broadcast_to(arr, (3,)))  # type: ignore[return-value]


@dataclass(frozen=True)
class ResidualScale:
    """Parameters of the residual scale, per axis (x, y, θ).

    Attributes:
        tau_s: (3,) time constant of the residuals' discounting, seconds (> 0).
        intercept: (3,) c, log of λ when there is no residual evidence.
        slope: (3,) b, how strongly λ follows the discounted residual (0: a constant scale).
        spread_slope: (3,) b^s ≥ 0, how strongly λ follows the discounted members' spread (0
            on every axis: the term is not used).
        spread_tau_s: (3,) time constant of the spread's discounting, seconds (> 0).
        spread_ref_mm: s_ref > 0, the spread the feature starts from before any row (mm).
    """

    tau_s: tuple[float, float, float]
    intercept: tuple[float, float, float]
    slope: tuple[float, float, float]
    spread_slope: tuple[float, float, float] = (0.0, 0.0, 0.0)
    spread_tau_s: tuple[float, float, float] = (1.0, 1.0, 1.0)
    spread_ref_mm: float = 1.0

    def __post_init__(self) -> None:
        for name in ("tau_s", "intercept", "slope", "spread_slope", "spread_tau_s"):
            object.__setattr__(self, name, _triple(name, getattr(self, name)))
        if min(self.tau_s) <= 0 or min(self.spread_tau_s) <= 0:
            raise ValueError(f"residual_scale.tau_s and spread_tau_s must be > 0, got "
                             f"{self.tau_s} and {self.spread_tau_s}")
        if min(self.spread_slope) < 0:
            raise ValueError(f"residual_scale.spread_slope must be >= 0, got "
                             f"{self.spread_slope}")
        ref = self.spread_ref_mm
        if isinstance(ref, bool) or not isinstance(ref, (int, float)) or not math.isfinite(ref) \
                or ref <= 0:
            raise ValueError(f"residual_scale.spread_ref_mm must be a number > 0, got {ref!r}")
        object.__setattr__(self, "spread_ref_mm", float(ref))

    @property
    def uses_spread(self) -> bool:
        """Whether the law reads the members' spread (needs it with the measurements)."""
        return max(self.spread_slope) > 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (a calibration entry's ``fusion.residual_scale``).

        The spread's keys only when the law uses it.
        """
        out: dict[str, Any] = {"tau_s": list(self.tau_s), "intercept": list(self.intercept),
                               "slope": list(self.slope)}
        if self.uses_spread:
            out.update(spread_slope=list(self.spread_slope), spread_tau_s=list(self.spread_tau_s),
                       spread_ref_mm=self.spread_ref_mm)
        return out

    @classmethod
    def from_dict(cls, values: Any) -> ResidualScale:
        """Inverse of `to_dict`; a missing or unknown key is an error."""
        keys = {"tau_s", "intercept", "slope"}
        if not isinstance(values, dict) or set(values) not in (keys, keys | _SPREAD_KEYS):
            raise ValueError("residual_scale must be an object with exactly the keys tau_s, "
                             "intercept, slope (and, with the members' spread, spread_slope, "
                             f"spread_tau_s, spread_ref_mm); got {values!r}")
        return cls(**values)

    def factors(self, sums: np.ndarray, weights: np.ndarray,
                spread_feature: np.ndarray | None = None) -> np.ndarray:
        """λ (T, 3) from the discounted residual sums and weights (T, 3).

        Also from the spread's feature (T, 3), `spread_feature`, when the law uses it.
        """
        eta = np.asarray(self.intercept) + np.asarray(self.slope) * residual_feature(sums,
                                                                                     weights)
        if self.uses_spread:
            if spread_feature is None:
                raise ValueError("this residual scale reads the members' spread: pass it")
            eta = eta + np.asarray(self.spread_slope) * spread_feature
        return np.exp(eta)


_SPREAD_KEYS = {"spread_slope", "spread_tau_s", "spread_ref_mm"}


def spread_feature(sums: np.ndarray, weights: np.ndarray, ref_mm: float) -> np.ndarray:
    """log((s_ref + S) / (1 + W)): the discounted mean members' spread as a log.

    Shrunk toward s_ref by one row.
    """
    return np.log(ref_mm + sums) - np.log1p(weights)


def residual_feature(sums: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """log((1 + S) / (1 + W)): the discounted mean of ε² as a log, shrunk toward 1 by one row."""
    return np.log1p(sums) - np.log1p(weights)


def normalised_residuals(z: np.ndarray, R: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """ε² (T, 3): squared residual of the measurements against the estimate over R's diagonal.

    Args:
        z: (T, 3) measurements [mm, mm, rad]; a row with a non-finite entry is missing.
        R: (T, 3, 3) their covariances.
        mean: (T, 3) the estimate.

    Returns:
        (T, 3), NaN on the rows without a measurement.
    """
    z = np.asarray(z, dtype=np.float64)
    diff = z - np.asarray(mean, dtype=np.float64)
    diff[:, 2] = wrap_angle(diff[:, 2])
    out = diff ** 2 / np.diagonal(np.asarray(R, dtype=np.float64), axis1=1, axis2=2)
    out[~np.isfinite(z).all(axis=1)] = np.nan
    return out


def discounted_sums(values: np.ndarray, decay: np.ndarray, *, two_sided: bool
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Discounted sums of ``values`` and of their count, along axis 0.

    Args:
        values: (T, n); NaN entries are absent.
        decay: (T, n) e^{−Δt/τ} from row t − 1 to row t (row 0 unused).
        two_sided: also sum the later rows (each row counted once).

    Returns:
        ``(S, W)``, each (T, n).
    """
    present = np.isfinite(values)
    v = np.where(present, values, 0.0)
    c = present.astype(np.float64)
    T = v.shape[0]
    S, W = np.empty_like(v), np.empty_like(v)
    s, w = np.zeros(v.shape[1:]), np.zeros(v.shape[1:])
    for t in range(T):
        if t:
            s, w = s * decay[t], w * decay[t]
        s, w = s + v[t], w + c[t]
        S[t], W[t] = s, w
    if two_sided and T > 1:
        s, w = np.zeros(v.shape[1:]), np.zeros(v.shape[1:])
        for t in range(T - 2, -1, -1):
            s, w = (s + v[t + 1]) * decay[t + 1], (w + c[t + 1]) * decay[t + 1]
            S[t] += s
            W[t] += w
    return S, W


def scale_covariances(cov: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """D P D per row, D = diag(√λ): (T, 3, 3) covariances, (T, 3) factors."""
    d = np.sqrt(np.asarray(factors, dtype=np.float64))
    return np.asarray(cov, dtype=np.float64) * d[:, :, None] * d[:, None, :]


def scaled_covariances(scale: ResidualScale | None, z: np.ndarray, R: np.ndarray,
                       mean: np.ndarray, cov: np.ndarray, dt_s: np.ndarray, *,
                       two_sided: bool, spread: np.ndarray | None = None) -> np.ndarray:
    """An episode's covariances under the residual scale (``cov`` itself when ``scale`` is None).

    Args:
        scale: the fitted parameters, or None.
        z: (T, 3) measurements.
        R: (T, 3, 3) their (scaled) covariances.
        mean: (T, 3) the estimate.
        cov: (T, 3, 3) its covariance.
        dt_s: (T,) time since the previous row, seconds (row 0 unused).
        two_sided: the smoother's form (later residuals count too).
        spread: (T,) the members' spread [mm] (`ModelSet.member_spread`), required when the law
            uses it; read on the rows with a measurement.

    Raises:
        ValueError: the law reads the spread and none was given.
    """
    if scale is None:
        return cov
    dt = np.asarray(dt_s, dtype=np.float64)[:, None]
    S, W = discounted_sums(normalised_residuals(z, R, mean), np.exp(-dt / np.asarray(scale.tau_s)),
                           two_sided=two_sided)
    feature = None
    if scale.uses_spread:
        if spread is None:
            raise ValueError("this residual scale reads the members' spread: pass it")
        measured = np.isfinite(np.asarray(z, dtype=np.float64)).all(axis=1)
        rows = np.where(measured, np.asarray(spread, dtype=np.float64), np.nan)
        Ss, Ws = discounted_sums(np.repeat(rows[:, None], 3, axis=1),
                                 np.exp(-dt / np.asarray(scale.spread_tau_s)),
                                 two_sided=two_sided)
        feature = spread_feature(Ss, Ws, scale.spread_ref_mm)
    return scale_covariances(cov, scale.factors(S, W, feature))


class ResidualScaleState:
    """The causal residual scale one step at a time (an online filter's `step`).

    Gives the same factors as `scaled_covariances` with ``two_sided=False`` on the same rows; the
    arithmetic is on the three axes as floats, as it runs once per control step.
    """

    def __init__(self, scale: ResidualScale):
        """Args: scale: the fitted parameters."""
        self.scale = scale
        self.reset()

    def reset(self) -> None:
        """Start an episode."""
        self._sum = [0.0, 0.0, 0.0]
        self._weight = [0.0, 0.0, 0.0]
        self._spread_sum = [0.0, 0.0, 0.0]
        self._spread_weight = [0.0, 0.0, 0.0]

    def step(self, z: np.ndarray, R: np.ndarray, mean: np.ndarray, cov: np.ndarray,
             dt_s: float, spread: float | None = None) -> np.ndarray:
        """Fold in one row; returns its (3, 3) scaled covariance.

        Args:
            z: (3,) measurement (non-finite: none this row).
            R: (3, 3) its covariance.
            mean: (3,) the estimate at this row.
            cov: (3, 3) its covariance.
            dt_s: seconds since the previous row (ignored at the first).
            spread: the members' spread of this row [mm], required when the law uses it (read
                only when the row has a measurement).
        """
        zs = [float(v) for v in z]
        present = all(math.isfinite(v) for v in zs)
        sc = self.scale
        if sc.uses_spread and present and spread is None:
            raise ValueError("this residual scale reads the members' spread: pass it")
        root = [0.0, 0.0, 0.0]
        for a in range(3):
            extra = 0.0
            if sc.uses_spread:
                decay = math.exp(-float(dt_s) / sc.spread_tau_s[a])
                ss, ws = self._spread_sum[a] * decay, self._spread_weight[a] * decay
                if present:
                    ss += float(spread)
                    ws += 1.0
                self._spread_sum[a], self._spread_weight[a] = ss, ws
                extra = sc.spread_slope[a] * (math.log(sc.spread_ref_mm + ss) - math.log1p(ws))
            decay = math.exp(-float(dt_s) / sc.tau_s[a])
            s, w = self._sum[a] * decay, self._weight[a] * decay
            if present:
                diff = zs[a] - float(mean[a])
                if a == 2:
                    diff = (diff + math.pi) % (2.0 * math.pi) - math.pi
                s += diff * diff / float(R[a, a])
                w += 1.0
            self._sum[a], self._weight[a] = s, w
            root[a] = math.exp(0.5 * (sc.intercept[a] + extra
                                      + sc.slope[a] * (math.log1p(s) - math.log1p(w))))
        d = np.array(root)
        return np.asarray(cov, dtype=np.float64) * np.outer(d, d)
