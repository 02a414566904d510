"""The training envelope: the range of every feature, action, step time and pose a model set saw.

`fit_envelope` fits it on the training role; the model set stores it as ``envelope.json``
(`Envelope.to_dict` / `Envelope.from_dict`). The gate (`hapticpose.estimation.gating`) compares
samples with it; the estimators take their uninformed pose prior and the motion prior of a gated
step from it (`pose_prior`, `gated_motion_cov`), or the defaults here without one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hapticpose.errors import HapticposeError
from hapticpose.estimation.alignment import AlignmentError, first_row_mean

ENVELOPE_FORMAT = "hapticpose-envelope"
ENVELOPE_VERSION = 1
#: The pose belief when nothing is known (no glance, no usable measurement yet) and the model
#: set has no envelope: σ 100 mm (the size of the hand's workspace) and π rad, centred at 0.
DEFAULT_POSE_PRIOR = (np.zeros(3), np.diag([1e4, 1e4, np.pi ** 2]))
#: Per-step σ of a motion step without a prior when the set has no envelope (mm, mm, rad).
UNKNOWN_MOTION_SIGMA = (5.0, 5.0, 0.1)
NO_ENVELOPE_WARNING = ("the model set has no training envelope (envelope.json): only non-finite "
                       "samples and time faults are gated, not out-of-range values or glitches "
                       "(retrain, or add one with `hapticpose models upgrade DIR --out DIR2 "
                       "--envelope-data PATH`)")


class EnvelopeError(HapticposeError, ValueError):
    """An envelope is malformed (missing keys, wrong shapes, non-finite or inverted ranges)."""


@dataclass(frozen=True, eq=False)
class Envelope:
    """The training range of every feature, action and step time.

    Attributes:
        low, high: (6,) feature range ``[q1, q2, L1, L2, F1, F2]`` (published units): rows with a
            value outside it are gated.
        step: (6,) largest plausible one-step change per feature; a row whose change from the
            last accepted row exceeds it (× √(steps since that row)) is a glitch candidate.
        action_low, action_high: (2,) action range.
        dt_s: nominal step time, seconds (the training median).
        pose_mean: (3,) mean training pose [mm, mm, rad] (the belief when nothing is known).
        pose_cov: (3, 3) its covariance.
        pose_step_cov: (3, 3) covariance of one nominal step of true pose change (×4: twice
            the training σ, for the tails), the motion prior of a step whose own is gated.
        info: how it was fitted (rows, quantiles, margins).
        start_mean: (6,) mean first feature row of the training episodes, the reference of the
            unlabelled session alignment (`hapticpose.estimation.alignment`); None in envelopes
            written before it was recorded.
    """

    low: np.ndarray
    high: np.ndarray
    step: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray
    dt_s: float
    pose_mean: np.ndarray
    pose_cov: np.ndarray
    pose_step_cov: np.ndarray
    info: dict = field(default_factory=dict)
    start_mean: np.ndarray | None = None

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Envelope:
        """Parse and validate the JSON form written by `to_dict`.

        Raises:
            EnvelopeError: a key is missing, a shape is wrong, a value is not finite, a range is
                empty or a scale not positive.
        """
        if not isinstance(d, dict) or d.get("format") != ENVELOPE_FORMAT:
            raise EnvelopeError("envelope: not a hapticpose envelope (format key)")
        if d.get("version") != ENVELOPE_VERSION:
            raise EnvelopeError(f"envelope: version {d.get('version')!r}, this hapticpose reads "
                                f"{ENVELOPE_VERSION}")
        shapes = {"low": (6,), "high": (6,), "step": (6,), "action_low": (2,),
                  "action_high": (2,), "dt_s": (), "pose_mean": (3,), "pose_cov": (3, 3),
                  "pose_step_cov": (3, 3)}
        arrays = {}
        for key, shape in shapes.items():
            if key not in d:
                raise EnvelopeError(f"envelope: missing key {key!r}")
            try:
                arr = np.asarray(d[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise EnvelopeError(f"envelope: {key!r} is not numeric") from None
            if arr.shape != shape or not np.isfinite(arr).all():
                raise EnvelopeError(f"envelope: {key!r} must be a finite array of shape {shape}")
            arrays[key] = arr
        if (arrays["low"] >= arrays["high"]).any() or (
                arrays["action_low"] >= arrays["action_high"]).any():
            raise EnvelopeError("envelope: a range has low >= high")
        if (arrays["step"] <= 0).any() or arrays["dt_s"] <= 0:
            raise EnvelopeError("envelope: step and dt_s must be > 0")
        for key in ("pose_cov", "pose_step_cov"):
            try:
                np.linalg.cholesky(arrays[key])
            except np.linalg.LinAlgError:
                raise EnvelopeError(f"envelope: {key} is not positive definite") from None
        start_mean = None
        if d.get("start_mean") is not None:   # optional: older envelopes lack it
            try:
                start_mean = np.asarray(d["start_mean"], dtype=np.float64)
            except (TypeError, ValueError):
                raise EnvelopeError("envelope: 'start_mean' is not numeric") from None
            if start_mean.shape != (6,) or not np.isfinite(start_mean).all():
                raise EnvelopeError("envelope: 'start_mean' must be a finite array of shape (6,)")
        info = d.get("info", {})
        if not isinstance(info, dict):
            raise EnvelopeError(f"envelope: 'info' must be an object, got {type(info).__name__}")
        dt = float(arrays.pop("dt_s"))
        return cls(dt_s=dt, info=dict(info), start_mean=start_mean, **arrays)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (``ModelSet.envelope``)."""
        return {"format": ENVELOPE_FORMAT, "version": ENVELOPE_VERSION,
                "columns": ["q1", "q2", "L1", "L2", "F1", "F2"],
                "low": self.low.tolist(), "high": self.high.tolist(),
                "step": self.step.tolist(), "action_low": self.action_low.tolist(),
                "action_high": self.action_high.tolist(), "dt_s": float(self.dt_s),
                "pose_mean": self.pose_mean.tolist(), "pose_cov": self.pose_cov.tolist(),
                "pose_step_cov": self.pose_step_cov.tolist(),
                "start_mean": None if self.start_mean is None else self.start_mean.tolist(),
                "info": dict(self.info)}


def fit_envelope(episodes: Sequence[Any], *, quantile: float = 0.001, range_margin: float = 3.0,
                 step_quantile: float = 0.999, step_margin: float = 3.0,
                 action_margin: float = 2.0) -> dict[str, Any]:
    """Fit the training envelope on episodes (the training role).

    Per feature: the range is the [quantile, 1 − quantile] interval widened by ``range_margin``
    robust scales (IQR / 1.349) on each side; the step scale is ``step_margin`` × the
    ``step_quantile`` of the absolute one-row change (floored at 1e-3 of the range). Actions:
    their range widened by ``action_margin`` × its width on each side. Non-finite rows are
    ignored. ``start_mean`` is the mean of the episodes' finite first rows (`first_row_mean`).

    Args:
        episodes: `hapticpose.data.Episode` objects (features (T, 6), action (T, 2), time (T,),
            pose (T, 3) or None).
        quantile: the range starts as each feature's [quantile, 1 − quantile] interval.
        range_margin: robust scales (IQR / 1.349) the range is widened by on each side.
        step_quantile: quantile of a feature's absolute one-row change that sets its step scale.
        step_margin: the step scale as a multiple of that quantile.
        action_margin: widening of the action range on each side, as a multiple of its width.

    Returns:
        The JSON-able envelope dict (``Envelope.to_dict``).

    Raises:
        EnvelopeError: no finite rows to fit on.
    """
    feats, steps, acts, dts, poses, pose_steps = [], [], [], [], [], []
    for ep in episodes:
        f = np.asarray(ep.features, dtype=np.float64)
        ok = np.isfinite(f).all(axis=1)
        feats.append(f[ok])
        d = np.abs(np.diff(f, axis=0))
        steps.append(d[ok[1:] & ok[:-1]])
        acts.append(np.asarray(ep.action, dtype=np.float64))
        dts.append(np.diff(np.asarray(ep.time, dtype=np.float64)))
        if getattr(ep, "pose", None) is not None:
            poses.append(np.asarray(ep.pose, dtype=np.float64))
            # the falling rows at the end of a drop are not motion in the hand
            keep = len(ep) - (3 if getattr(ep, "end_reason", "") == "drop" else 0)
            dp = np.diff(poses[-1][:max(keep, 1)], axis=0)
            dp[:, 2] = (dp[:, 2] + np.pi) % (2 * np.pi) - np.pi
            pose_steps.append(dp)
    F = np.concatenate(feats) if feats else np.zeros((0, 6))
    if F.shape[0] < 2:
        raise EnvelopeError("envelope: fewer than two finite feature rows to fit on")
    lo_q, hi_q = np.quantile(F, [quantile, 1.0 - quantile], axis=0)
    q25, q75 = np.quantile(F, [0.25, 0.75], axis=0)
    span = np.maximum(hi_q - lo_q, 1e-9)
    scale = np.maximum((q75 - q25) / 1.349, 0.05 * span)
    D = np.concatenate(steps) if steps else np.zeros((0, 6))
    step = step_margin * (np.quantile(D, step_quantile, axis=0) if len(D) else span)
    step = np.maximum(step, 1e-3 * span)
    A = np.concatenate(acts)
    A = A[np.isfinite(A).all(axis=1)]
    a_lo, a_hi = (A.min(axis=0), A.max(axis=0)) if len(A) else (-np.ones(2), np.ones(2))
    a_span = np.maximum(a_hi - a_lo, 1e-6)
    dt = np.concatenate(dts)
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if poses:
        P = np.concatenate(poses)
        pose_mean = P.mean(axis=0)
        pose_mean[2] = math.atan2(np.sin(P[:, 2]).mean(), np.cos(P[:, 2]).mean())
        dev = P - pose_mean
        dev[:, 2] = (dev[:, 2] + np.pi) % (2 * np.pi) - np.pi
        pose_cov = np.cov(dev.T) + np.diag([1.0, 1.0, 1e-4])
    else:
        pose_mean, pose_cov = DEFAULT_POSE_PRIOR
    dP = np.concatenate(pose_steps) if pose_steps else np.zeros((0, 3))
    if len(dP) >= 2:
        pose_step_cov = 4.0 * (dP.T @ dP) / len(dP) + np.diag([1e-4, 1e-4, 1e-8])
    else:
        pose_step_cov = np.diag(np.square(UNKNOWN_MOTION_SIGMA))
    try:
        start_mean = first_row_mean(episodes)
    except AlignmentError:             # no finite first row: the set gets no reference
        start_mean = None
    env = Envelope(low=lo_q - range_margin * scale, high=hi_q + range_margin * scale, step=step,
                   action_low=a_lo - action_margin * a_span,
                   action_high=a_hi + action_margin * a_span,
                   dt_s=float(np.median(dt)) if len(dt) else 0.11,
                   pose_mean=np.asarray(pose_mean, float), pose_cov=np.asarray(pose_cov, float),
                   pose_step_cov=pose_step_cov,
                   start_mean=start_mean,
                   info={"episodes": len(feats), "rows": int(F.shape[0]), "quantile": quantile,
                         "range_margin": range_margin, "step_quantile": step_quantile,
                         "step_margin": step_margin, "action_margin": action_margin})
    return env.to_dict()


def envelope_of(models: Any) -> Envelope | None:
    """The parsed envelope of a model set (``models.envelope``), or None when it has none."""
    raw = getattr(models, "envelope", None)
    return None if raw is None else Envelope.from_dict(raw)


def gated_motion_cov(envelope: Envelope | None, default: np.ndarray) -> np.ndarray:
    """(3, 3) covariance of one nominal step whose motion prior is gated.

    The training pose change (`Envelope.pose_step_cov`), or ``default`` (the fusion's unknown
    motion) without an envelope.
    """
    return np.array(default if envelope is None else envelope.pose_step_cov, dtype=np.float64)


def pose_prior(envelope: Envelope | None) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), cov (3, 3)) of the pose when nothing is known yet."""
    if envelope is None:
        return DEFAULT_POSE_PRIOR[0].copy(), DEFAULT_POSE_PRIOR[1].copy()
    return envelope.pose_mean.copy(), envelope.pose_cov.copy()


def warn_without_envelope(models: Any) -> None:
    """Print `NO_ENVELOPE_WARNING` on one stderr line, once per model set object."""
    import sys

    if getattr(models, "envelope", None) is not None:
        return
    key = id(models)
    if key in _WARNED:
        return
    _WARNED.add(key)
    sys.stderr.write(f"hapticpose: warning: {NO_ENVELOPE_WARNING}\n")


_WARNED: set[int] = set()
