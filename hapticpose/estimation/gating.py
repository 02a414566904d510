"""Gating of bad samples: which rows an estimator must treat as missing, and why.

A row is *gated* when its sample cannot be trusted: a non-finite feature, a feature far outside
the training envelope, a one-row glitch or a short burst (a jump from the recent history larger
than the training data's step changes), a NaN, repeated or non-increasing time (online), or an
absurd or non-finite action. A gated value is never clipped and used: the estimators drop the
measurement of every observation window that contains the row and the motion prior of every step
whose rows contain it (the covariance then grows as over a gap). See ``docs/robustness.md``.

The training envelope (`fit_envelope`, stored in the model set as ``envelope.json``) is what the
range and jump tests compare with. Without an envelope only non-finite values and time faults are
gated.

Everything here is pure numpy: `gate_step` is the one-sample rule (the online filters call it
through `OnlineGate`), `gate_episode` / `gate_rows` fold it over an episode, so the batch and the
online paths gate the same rows.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from hapticpose.errors import HapticposeError

ENVELOPE_FORMAT = "hapticpose-envelope"
ENVELOPE_VERSION = 1
#: The pose belief when nothing is known (no glance, no usable measurement yet) and the model
#: set has no envelope: σ 100 mm (the size of the hand's workspace) and π rad, centred at 0.
DEFAULT_POSE_PRIOR = (np.zeros(3), np.diag([1e4, 1e4, np.pi ** 2]))
#: Per-step σ of a motion step without a prior when the set has no envelope (mm, mm, rad).
UNKNOWN_MOTION_SIGMA = (5.0, 5.0, 0.1)
NO_ENVELOPE_WARNING = ("the model set has no training envelope (envelope.json): only non-finite "
                       "samples and time faults are gated, not out-of-range values or glitches "
                       "(retrain, or add one with `hapticpose models upgrade`)")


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
        dt = float(arrays.pop("dt_s"))
        return cls(dt_s=dt, info=dict(d.get("info", {})), **arrays)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (``ModelSet.envelope``)."""
        return {"format": ENVELOPE_FORMAT, "version": ENVELOPE_VERSION,
                "columns": ["q1", "q2", "L1", "L2", "F1", "F2"],
                "low": self.low.tolist(), "high": self.high.tolist(),
                "step": self.step.tolist(), "action_low": self.action_low.tolist(),
                "action_high": self.action_high.tolist(), "dt_s": float(self.dt_s),
                "pose_mean": self.pose_mean.tolist(), "pose_cov": self.pose_cov.tolist(),
                "pose_step_cov": self.pose_step_cov.tolist(), "info": dict(self.info)}


def fit_envelope(episodes: Sequence[Any], *, quantile: float = 0.001, range_margin: float = 3.0,
                 step_quantile: float = 0.999, step_margin: float = 3.0,
                 action_margin: float = 2.0) -> dict[str, Any]:
    """Fit the training envelope on episodes (the training role).

    Per feature: the range is the [quantile, 1 − quantile] interval widened by ``range_margin``
    robust scales (IQR / 1.349) on each side; the step scale is ``step_margin`` × the
    ``step_quantile`` of the absolute one-row change (floored at 1e-3 of the range). Actions:
    their range widened by ``action_margin`` × its width on each side. Non-finite rows are
    ignored.

    Args:
        episodes: `hapticpose.data.Episode` objects (features (T, 6), action (T, 2), time (T,),
            pose (T, 3) or None).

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
    env = Envelope(low=lo_q - range_margin * scale, high=hi_q + range_margin * scale, step=step,
                   action_low=a_lo - action_margin * a_span,
                   action_high=a_hi + action_margin * a_span,
                   dt_s=float(np.median(dt)) if len(dt) else 0.11,
                   pose_mean=np.asarray(pose_mean, float), pose_cov=np.asarray(pose_cov, float),
                   pose_step_cov=pose_step_cov,
                   info={"episodes": len(feats), "rows": int(F.shape[0]), "quantile": quantile,
                         "range_margin": range_margin, "step_quantile": step_quantile,
                         "step_margin": step_margin, "action_margin": action_margin})
    return env.to_dict()


def envelope_of(models: Any) -> Envelope | None:
    """The parsed envelope of a model set (``models.envelope``), or None when it has none."""
    raw = getattr(models, "envelope", None)
    return None if raw is None else Envelope.from_dict(raw)


def gated_motion_cov(envelope: Envelope | None, default: np.ndarray) -> np.ndarray:
    """(3, 3) covariance of one nominal step whose motion prior is gated: the training pose
    change (`Envelope.pose_step_cov`), or ``default`` (the fusion's unknown motion) without an
    envelope."""
    return np.array(default if envelope is None else envelope.pose_step_cov, dtype=np.float64)


def pose_prior(envelope: Envelope | None) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), cov (3, 3)) of the pose when nothing is known yet."""
    if envelope is None:
        return DEFAULT_POSE_PRIOR[0].copy(), DEFAULT_POSE_PRIOR[1].copy()
    return envelope.pose_mean.copy(), envelope.pose_cov.copy()


@dataclass(frozen=True)
class GateConfig:
    """Gating settings.

    Attributes:
        max_burst: longest run of rows treated as a glitch: a change that persists (consistent
            rows) longer than this is a real change and is accepted.
        columns: feature columns to gate (those the model set uses; others are not read).
    """

    max_burst: int = 5
    columns: tuple[int, ...] = (0, 1, 2, 3, 4, 5)


class GateState(NamedTuple):
    """What the online rule remembers between samples (immutable; `gate_step` returns a new one).

    Attributes:
        ref: the last accepted row's gated columns (floats), or None.
        ref_clock: its clock (nominal steps since the episode start).
        run: consecutive deviating rows that agree with each other.
        run_row: the last deviating row, or None.
        run_clock: its clock.
        last_time: last valid sample time (s), or None.
        clock: nominal steps since the start, at the last sample.
        rows: samples seen.
    """

    ref: tuple | None = None
    ref_clock: float = 0.0
    run: int = 0
    run_row: tuple | None = None
    run_clock: float = 0.0
    last_time: float | None = None
    clock: float = 0.0
    rows: int = 0


class Verdict(NamedTuple):
    """The gate's decision on one sample.

    Attributes:
        row_bad: the feature row is unusable (non-finite, out of range, glitch, bad time): every
            window and motion step that contains it is missing.
        action_bad: the action since the previous sample is unusable: that motion step is
            missing.
        time_bad: the time was NaN, repeated or going back (also sets ``row_bad``).
        reason: a short word for the first failed test (``""`` when nothing was gated).
    """

    row_bad: bool
    action_bad: bool
    time_bad: bool = False
    reason: str = ""

    @property
    def gated(self) -> bool:
        """Whether the sample is flagged at all."""
        return self.row_bad or self.action_bad


def gate_step(state: GateState, features: np.ndarray, action: np.ndarray | None,
              time_s: float | None, envelope: Envelope | None,
              cfg: GateConfig = GateConfig()) -> tuple[GateState, Verdict]:
    """Gate one sample.

    Args:
        state: the rule's state after the previous sample (``GateState()`` at the start).
        features: (6,) ``[q1, q2, L1, L2, F1, F2]``.
        action: (2,) action applied since the previous sample, or None (first sample).
        time_s: sample time, seconds, or None (then one nominal step is assumed).
        envelope: the training envelope, or None (only non-finite values and times are gated).
        cfg: settings.

    Returns:
        ``(new state, verdict)``.
    """
    # plain floats: this runs every online filter step, where numpy's per-call cost dominates
    rule = _rule(envelope, cfg)
    row = np.asarray(features, dtype=np.float64).tolist()
    x = tuple(row[c] for c in cfg.columns)
    time_bad = False
    last_time = state.last_time
    step_gap = 1.0
    if time_s is not None:
        t = float(time_s)
        if not math.isfinite(t) or (last_time is not None and t <= last_time):
            time_bad = True
        else:
            if last_time is not None and rule.dt_s is not None:
                step_gap = max((t - last_time) / rule.dt_s, 1.0)
            last_time = t
    clock = state.clock + (step_gap if state.rows else 0.0)
    action_bad = False
    if action is not None:
        a = np.asarray(action, dtype=np.float64).tolist()
        action_bad = not all(math.isfinite(v) for v in a) or (rule.a_low is not None and any(
            v < lo or v > hi for v, lo, hi in zip(a, rule.a_low, rule.a_high, strict=True)))
    base = GateState(state.ref, state.ref_clock, state.run, state.run_row, state.run_clock,
                     last_time, clock, state.rows + 1)
    reason = "time" if time_bad else ""
    if not reason and not all(math.isfinite(v) for v in x):
        reason = "non-finite"
    if not reason and rule.low is not None and any(
            v < lo or v > hi for v, lo, hi in zip(x, rule.low, rule.high, strict=True)):
        reason = "range"
    if reason:
        return base, Verdict(True, action_bad, time_bad, reason)
    ok = Verdict(False, action_bad, False, "action" if action_bad else "")
    if rule.step is None or state.ref is None:
        return _accept(base, x), ok
    if not _jumps(x, state.ref, rule.step, clock - state.ref_clock):
        return _accept(base, x), ok
    run = 1
    if state.run_row is not None and not _jumps(x, state.run_row, rule.step,
                                                clock - state.run_clock):
        run = state.run + 1
    if run > cfg.max_burst:  # the change persisted: it is real, take it as the new reference
        return _accept(base, x), ok
    new = GateState(state.ref, state.ref_clock, run, x, clock, last_time, clock, base.rows)
    return new, Verdict(True, action_bad, False, "jump")


def _jumps(x: tuple, ref: tuple, step: tuple, steps: float) -> bool:
    """Whether some |x − ref| exceeds step × √steps (steps ≥ 1)."""
    k = math.sqrt(steps) if steps > 1.0 else 1.0
    return any(abs(v - r) > s * k for v, r, s in zip(x, ref, step, strict=True))


@dataclass(frozen=True)
class _Rule:
    """An envelope's numbers for `gate_step`'s columns, as Python floats (None: no envelope)."""

    low: tuple | None
    high: tuple | None
    step: tuple | None
    a_low: tuple | None
    a_high: tuple | None
    dt_s: float | None


@functools.lru_cache(maxsize=64)
def _rule(envelope: Envelope | None, cfg: GateConfig) -> _Rule:
    if envelope is None:
        return _Rule(None, None, None, None, None, None)
    cols = list(cfg.columns)
    return _Rule(tuple(envelope.low[cols].tolist()), tuple(envelope.high[cols].tolist()),
                 tuple(envelope.step[cols].tolist()), tuple(envelope.action_low.tolist()),
                 tuple(envelope.action_high.tolist()), float(envelope.dt_s))


def _accept(state: GateState, x: tuple) -> GateState:
    return GateState(x, state.clock, 0, None, 0.0, state.last_time, state.clock, state.rows)


@dataclass(frozen=True)
class GateResult:
    """Gating of a whole episode.

    Attributes:
        row_bad: (T,) feature rows that are unusable.
        action_bad: (T,) ``action_bad[t]``: the action into row t (``action[t − 1]``) is unusable
            (False at row 0).
        reasons: (T,) short reason per row (``""`` when not gated).
    """

    row_bad: np.ndarray
    action_bad: np.ndarray
    reasons: tuple[str, ...]

    @property
    def gated(self) -> np.ndarray:
        """(T,) bool: rows flagged (``row_bad | action_bad``)."""
        return self.row_bad | self.action_bad


def gate_episode(features: np.ndarray, action: np.ndarray, time_s: np.ndarray | None,
                 envelope: Envelope | None, cfg: GateConfig = GateConfig()) -> GateResult:
    """`gate_step` folded over an episode (the same rows as the online path gates).

    Args:
        features: (T, 6).
        action: (T, 2); ``action[t]`` moves the hand from row t to t+1 (the last is unused).
        time_s: (T,) seconds, or None.
        envelope: training envelope or None.
        cfg: settings.
    """
    features = np.asarray(features, dtype=np.float64)
    action = np.asarray(action, dtype=np.float64)
    T = features.shape[0]
    if features.shape != (T, 6) or action.shape != (T, 2):
        raise ValueError(f"features (T, 6) and action (T, 2) expected, got {features.shape} "
                         f"and {action.shape}")
    if time_s is not None and np.shape(time_s) != (T,):
        raise ValueError(f"time must have shape ({T},), got {np.shape(time_s)}")
    state = GateState()
    row_bad = np.zeros(T, dtype=bool)
    action_bad = np.zeros(T, dtype=bool)
    reasons = []
    for t in range(T):
        state, v = gate_step(state, features[t], None if t == 0 else action[t - 1],
                             None if time_s is None else float(time_s[t]), envelope, cfg)
        row_bad[t], action_bad[t] = v.row_bad, v.action_bad
        reasons.append(v.reason)
    return GateResult(row_bad, action_bad, tuple(reasons))


def gate_rows(features: np.ndarray, action: np.ndarray, time_s: np.ndarray | None,
              envelope: Envelope | dict | None, cfg: GateConfig = GateConfig()) -> np.ndarray:
    """(T,) bool: the rows of an episode an estimator treats as missing (see `gate_episode`)."""
    if isinstance(envelope, dict):
        envelope = Envelope.from_dict(envelope)
    return gate_episode(features, action, time_s, envelope, cfg).gated


def affected(row_bad: np.ndarray, action_bad: np.ndarray, window: int, motion_rows: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """Which measurements and motion steps a set of gated rows spoils.

    Args:
        row_bad: (T,) unusable feature rows.
        action_bad: (T,) unusable action into each row.
        window: rows per observation window w (row t's window holds rows t−w+1..t).
        motion_rows: rows per motion-prior step (the step into row t reads rows
            t−motion_rows+1..t).

    Returns:
        ``(measurement_missing (T,), motion_missing (T−1,))``; ``motion_missing[t − 1]`` is the
        step from row t−1 to row t.
    """
    row_bad = np.asarray(row_bad, dtype=bool)
    T = row_bad.shape[0]
    meas = _recent_any(row_bad, window)
    motion = (_recent_any(row_bad, motion_rows) | np.asarray(action_bad, dtype=bool))[1:]
    return meas, motion[: max(T - 1, 0)]


def _recent_any(bad: np.ndarray, n: int) -> np.ndarray:
    """(T,) ``any(bad[max(0, t − n + 1) .. t])``."""
    c = np.concatenate([[0], np.cumsum(bad, dtype=np.int64)])
    t = np.arange(bad.shape[0])
    return (c[t + 1] - c[np.maximum(t + 1 - n, 0)]) > 0


def sanitized(features: np.ndarray, row_bad: np.ndarray) -> np.ndarray:
    """(T, 6) finite features for the learned models: gated rows replaced by the nearest earlier
    usable row (the first usable one at the start), remaining non-finite values (columns the
    models do not read) by 0.

    The outputs of every window that contains a replaced row are discarded (`affected`): the
    replacement only keeps garbage out of the networks, it is never used as data.
    """
    f = np.array(features, dtype=np.float64)
    bad = np.asarray(row_bad, dtype=bool)
    if bad.any() and not bad.all():
        good = np.flatnonzero(~bad)
        src = good[np.clip(np.searchsorted(good, np.arange(len(f)), side="right") - 1, 0, None)]
        f = f[src]
    f[~np.isfinite(f)] = 0.0
    return f


def sanitized_action(action: np.ndarray, action_bad: np.ndarray) -> np.ndarray:
    """(T, 2) actions with unusable ones zeroed (their motion steps are discarded)."""
    a = np.array(action, dtype=np.float64)
    # action_bad[t] flags action[t − 1]
    a[np.flatnonzero(np.asarray(action_bad, dtype=bool)[1:])] = 0.0
    a[~np.isfinite(a)] = 0.0
    return a


class OnlineGate:
    """`gate_step` with its state kept, for an online estimator (one `step` per sample)."""

    def __init__(self, envelope: Envelope | None, cfg: GateConfig = GateConfig()):
        """Args: envelope: training envelope or None; cfg: settings."""
        self.envelope = envelope
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        """Start an episode."""
        self.state = GateState()

    def step(self, features: np.ndarray, action: np.ndarray | None,
             time_s: float | None) -> Verdict:
        """Gate one sample (see `gate_step`)."""
        self.state, verdict = gate_step(self.state, features, action, time_s, self.envelope,
                                        self.cfg)
        return verdict


def gate_config_for(models: Any) -> GateConfig:
    """Gate settings for a model set: its feature set's columns."""
    fs = getattr(models, "feature_set", None)
    cols = tuple(getattr(fs, "columns", range(6)))
    return GateConfig(columns=cols)


def motion_rows_of(models: Any) -> int:
    """Rows one motion-prior step reads (2 when the models do not say)."""
    return int(getattr(getattr(models, "motion_prior", None), "rows", 2))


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
