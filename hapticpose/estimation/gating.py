"""Gating of bad samples: which rows an estimator must treat as missing, and why.

A row is *gated* when its sample cannot be trusted: a non-finite feature, a feature far outside
the training envelope, a one-row glitch or a short burst (a jump from the recent history larger
than the training data's step changes), a NaN, repeated or non-increasing time (online), or an
absurd or non-finite action. A gated value is never clipped and used: the estimators drop the
measurement of every observation window that contains the row, and treat the row as a sample
that never arrived in the motion prior: the step into a gated row has no motion prior (the
covariance grows as over a gap), and the step into the next usable row sums the motion prior over
the run's rows interpolated between the usable rows on either side (`MotionBridges`). See
``docs/robustness.md``.

The training envelope (`hapticpose.estimation.envelope`) is what the range and jump tests
compare with. Without an envelope only non-finite values and time faults are gated.

Everything here is pure numpy: `gate_step` is the one-sample rule (the online filters call it
through `OnlineGate`), `gate_episode` / `gate_rows` fold it over an episode, so the batch and the
online paths gate the same rows.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from hapticpose.estimation.envelope import Envelope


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


def affected(row_bad: np.ndarray, window: int) -> np.ndarray:
    """(T,) bool: the measurements a set of gated rows spoils.

    Row t's window holds rows t−window+1..t, so every window that contains a gated row.
    """
    return _recent_any(np.asarray(row_bad, dtype=bool), window)


@dataclass(frozen=True)
class MotionBridges:
    """The motion steps of an episode whose gated rows are bridged.

    A gated row is a sample that never arrived. The step into it has no motion prior (the
    covariance grows as over a gap). When the next usable row arrives, the rows of the run are
    known only by the usable rows on either side: the motion prior reads them linearly
    interpolated (`interpolated_rows`), one step at a time, so every network input stays in
    the training distribution, and the step into the usable row carries the sum of the run's
    steps (their deltas and their covariances).

    Attributes:
        usable: (n,) indices of the usable rows, increasing.
        span_ok: (n − 1,) the bridge from ``usable[i]`` to ``usable[i + 1]`` has usable actions
            (no action of the rows it spans is gated).
        missing: (T − 1,) steps with no motion prior: ``missing[t − 1]`` is the step into row t
            (a gated row, a row before the first usable one, or a bridge over a gated action).
    """

    usable: np.ndarray
    span_ok: np.ndarray
    missing: np.ndarray

    @property
    def runs(self) -> list[tuple[int, int]]:
        """``(a, b)`` per gated run: the usable rows on either side of it."""
        long = np.flatnonzero(np.diff(self.usable) > 1)
        return list(zip(self.usable[long].tolist(), self.usable[long + 1].tolist(), strict=True))

    def features(self, features: np.ndarray) -> np.ndarray:
        """(T, 6) what the motion prior reads.

        `sanitized` ``features`` with each gated run between two usable rows interpolated
        (`interpolated_rows`).
        """
        f = np.array(features, dtype=np.float64)
        for a, b in self.runs:
            f[a + 1:b] = interpolated_rows(f[a], f[b], b - a - 1)
        return f

    def summed(self, delta: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-step motion (T − 1, ...) of the interpolated rows → each bridge's sum.

        The sum goes in the slot of the step into its usable row (other slots unchanged;
        `missing` says which to drop).
        """
        delta, var = np.array(delta, dtype=np.float64), np.array(var, dtype=np.float64)
        for a, b in self.runs:
            delta[b - 1] = np.sum(delta[a:b], axis=0)
            var[b - 1] = np.sum(var[a:b], axis=0)
        return delta, var


def motion_bridges(row_bad: np.ndarray, action_bad: np.ndarray) -> MotionBridges:
    """The bridged motion steps of an episode (see `MotionBridges`).

    Args:
        row_bad: (T,) unusable feature rows.
        action_bad: (T,) unusable action into each row (``action_bad[t]`` flags ``action[t − 1]``).
    """
    row_bad = np.asarray(row_bad, dtype=bool)
    action_bad = np.asarray(action_bad, dtype=bool)
    T = row_bad.shape[0]
    usable = np.flatnonzero(~row_bad)
    c = np.concatenate([[0], np.cumsum(action_bad, dtype=np.int64)])
    # the actions into rows usable[i] + 1 .. usable[i + 1]
    span_ok = (c[usable[1:] + 1] - c[usable[:-1] + 1]) == 0
    missing = np.ones(max(T - 1, 0), dtype=bool)
    missing[usable[1:][span_ok] - 1] = False
    return MotionBridges(usable, span_ok, missing)


def interpolated_rows(last: np.ndarray, now: np.ndarray, n: int) -> np.ndarray:
    """(n, 6) the rows of a gated run of ``n`` between usable rows ``last`` and ``now`` (6,).

    Linear in the row index (batch and online paths alike).
    """
    k = np.arange(1, n + 1, dtype=np.float64)[:, None] / (n + 1)
    return last[None, :] + k * (now - last)[None, :]


def _recent_any(bad: np.ndarray, n: int) -> np.ndarray:
    """(T,) ``any(bad[max(0, t − n + 1) .. t])``."""
    c = np.concatenate([[0], np.cumsum(bad, dtype=np.int64)])
    t = np.arange(bad.shape[0])
    return (c[t + 1] - c[np.maximum(t + 1 - n, 0)]) > 0


def sanitized(features: np.ndarray, row_bad: np.ndarray) -> np.ndarray:
    """(T, 6) finite features for the learned models.

    Gated rows replaced by the nearest earlier usable row (the first usable one at the start),
    remaining non-finite values (columns the models do not read) by 0.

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

