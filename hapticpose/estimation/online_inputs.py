"""The inputs of an online estimator, one sample at a time: gate, observation window, models.

`OnlineModelInputs` is the one-step counterpart of `hapticpose.estimation.fusion.model_arrays`:
the same gate rule and the same scaling, so an online estimator fuses what the batch path would.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hapticpose.data.episode import wrap_angle
from hapticpose.estimation.contracts import EstimationModels
from hapticpose.estimation.fusion import FusionConfig, check_glance
from hapticpose.factors.error_process import gap_factors


@dataclass
class OnlineStep:
    """The model outputs of one online step (graph units, θ of z not yet unwrapped).

    Attributes:
        z: (3,) measurement, or NaN (3,) when the sample was unusable.
        R: (3, 3) critic covariance (scaled).
        delta: (3,) motion prior from the previous step, ``None`` at the first step.
        Q: (3, 3) its covariance (scaled, gap-inflated), ``None`` at the first step.
        gap: nominal steps since the previous sample (1 when no time is given).
        gated: the gate flagged this sample (`hapticpose.estimation.gating`).
        spread: Γ's members' position spread [mm] with the measurement, when
            `OnlineModelInputs.spread_wanted` (None otherwise, and without a measurement).
    """

    z: np.ndarray
    R: np.ndarray
    delta: np.ndarray | None
    Q: np.ndarray | None
    gap: float
    gated: bool = False
    spread: float | None = None


def sample_features(sample: Any, time_s: float | None = None
                    ) -> tuple[np.ndarray, float | None]:
    """``(features (6,), time_s)`` of an online sample.

    Args:
        sample: a (6,) array ``[q1, q2, L1, L2, F1, F2]`` or any object with ``.features`` (6,)
            and optionally ``.time`` (s) (duck-typed, so estimation never imports the drivers).
        time_s: explicit time, seconds; overrides the sample's.
    """
    if hasattr(sample, "features"):
        if time_s is None and getattr(sample, "time", None) is not None:
            time_s = float(sample.time)
        sample = sample.features
    features = np.asarray(sample, dtype=np.float64)
    if features.shape != (6,):
        raise ValueError(f"features must have shape (6,), got {features.shape}")
    return features, time_s


class OnlineModelInputs:
    """Keeps the observation window of an online estimator and evaluates the models per step.

    The window holds the last ``w`` usable rows, oldest first, padded at the episode start by
    repeating row 0 (the ModelSet contract). Every sample passes the gate
    (`hapticpose.estimation.gating.OnlineGate`, the same rule as the batch path). A gated row is
    a sample that never arrived: it is not pushed into the window, the measurement of the next
    ``w`` rows (whose windows would contain it) is missing, the step into it has no motion prior,
    and the step into the next usable row sums the motion prior over the run's rows interpolated
    from the last usable row to it, which then enter the window (`gating.MotionBridges`, as the
    batch path). A gated action spoils the step that spans it.
    """

    def __init__(self, models: EstimationModels, cfg: FusionConfig):
        """Args: models: a ``ModelSet``; cfg: fusion config."""
        from hapticpose.estimation import gating
        from hapticpose.estimation.envelope import envelope_of, gated_motion_cov

        self.models = models
        self.cfg = cfg
        #: also give each measurement's members' spread (a residual scale that reads it)
        self.spread_wanted = False
        self.window_len = int(models.window)
        self.gate = gating.OnlineGate(envelope_of(models), gating.gate_config_for(models))
        #: scaled covariance of one nominal step whose motion prior is missing or gated
        self.missing_motion_cov = cfg.scale_motion(gated_motion_cov(
            self.gate.envelope, cfg.unknown_motion_cov))
        self.reset(None)

    def reset(self, glance: np.ndarray | None) -> None:
        """Start an episode."""
        self.glance = check_glance(glance)
        self.window: np.ndarray | None = None
        #: the episode's first usable feature row, for a Γ relative to it (``needs_start``)
        self.start: np.ndarray | None = None
        self.last_time: float | None = None
        self.steps = 0
        #: usable rows since the last gated one (None: none gated this episode)
        self.clean_rows: int | None = None
        #: the gated run since the last usable row: the actions into its rows, any bad action
        self.bridge_actions: list[np.ndarray] = []
        self.bridge_bad = False
        self.gate.reset()

    def _missing(self, first: bool, gap: float, gated: bool) -> OnlineStep:
        return OnlineStep(np.full(3, np.nan), np.eye(3), None if first else np.zeros(3),
                          None if first else self.missing_motion_cov * gap, gap, gated)

    def push(self, features: Any, action: np.ndarray | None,
             time_s: float | None = None) -> OnlineStep:
        """Evaluate the models on one incoming sample.

        Args:
            features: (6,) haptic features, or a sample with ``.features`` (6,) and ``.time``
                (s) — a `hapticpose.drivers.HapticSample` as ``Hand.read()`` returns it.
            action: (2,) action applied since the previous step, or ``None``.
            time_s: sample time, seconds (``None``: the sample's own ``.time`` if it has one,
                else one nominal step after the previous sample).
        """
        features, time_s = sample_features(features, time_s)
        verdict = self.gate.step(features, action, time_s)
        gap = 1.0
        if time_s is not None and not verdict.time_bad:
            if self.last_time is not None:
                gap = float(gap_factors(np.array([time_s - self.last_time]),
                                        self.cfg.default_dt_s, self.cfg.bias.max_gap_factor)[0])
            self.last_time = float(time_s)
        first = self.steps == 0
        self.steps += 1
        if verdict.row_bad:
            self.clean_rows = 0
            if self.window is not None:
                self.bridge_bad = self.bridge_bad or verdict.action_bad or action is None
                self.bridge_actions.append(np.zeros(2) if self.bridge_bad
                                           else np.asarray(action, dtype=np.float64))
            return self._missing(first, gap, True)
        if self.clean_rows is not None:
            self.clean_rows += 1
        g = self.glance if getattr(self.models.feature_set, "glance", False) else None
        delta = Q = None
        if self.window is None:
            self.window = np.repeat(features[None, :], self.window_len, axis=0)
            self.start = np.array(features, dtype=np.float64)
            if not first:
                delta = np.zeros(3)
                Q = self.missing_motion_cov * gap
        else:
            if self.bridge_bad or verdict.action_bad:
                self._push_run(features)
                delta = np.zeros(3)
                Q = self.missing_motion_cov * gap
            else:
                act = np.zeros(2) if action is None else np.asarray(action, dtype=np.float64)
                delta, Q = self._bridged_step(features, act, g)
                Q = self.cfg.scale_motion(Q)
                if gap != 1.0:  # × 1.0 would change no number: skipped at the nominal gap
                    Q = Q * gap
        self.bridge_actions, self.bridge_bad = [], False
        if self.clean_rows is not None and self.clean_rows < self.window_len:
            return OnlineStep(np.full(3, np.nan), np.eye(3), delta, Q, gap, verdict.gated)
        spread = None
        if self.spread_wanted:
            z, R, spread = self.models.measure_window_with_spread(self.window, g, self.start)
        else:
            z, R = self.models.measure_window(self.window, g, self.start)
        return OnlineStep(np.asarray(z, dtype=np.float64),
                          self.cfg.scale_measurement(np.asarray(R, dtype=np.float64)),
                          delta, Q, gap, verdict.gated, spread)

    def _run_rows(self, features: np.ndarray) -> np.ndarray:
        """(n + 1, 6) what enters the window now (`gating.MotionBridges`).

        The gated run's rows interpolated from the window's last row, then ``features``.
        """
        from hapticpose.estimation import gating

        rows = gating.interpolated_rows(self.window[-1], features, len(self.bridge_actions))
        return np.concatenate((rows, features[None, :]))

    def _push(self, row: np.ndarray) -> None:
        self.window = np.concatenate((self.window[1:], row[None, :]))

    def _push_run(self, features: np.ndarray) -> None:
        """The run's rows and ``features`` into the window, with no motion prior."""
        for row in self._run_rows(features):
            self._push(row)

    def _bridged_step(self, features: np.ndarray, action: np.ndarray, glance: np.ndarray | None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The motion prior (delta (3,), unscaled Q (3, 3)) into a usable row.

        Summed over the gated run's interpolated rows before it; pushes them all into the
        window.
        """
        if not self.bridge_actions:  # the usual step: the previous row was usable
            delta, Q = self.models.motion_step(self.window, features, action, glance)
            self._push(features)
            delta = np.array(delta, dtype=np.float64)
            delta[2] = wrap_angle(delta[2])
            return delta, np.asarray(Q, dtype=np.float64)
        deltas, covs = [], []
        for row, act in zip(self._run_rows(features), (*self.bridge_actions, action),
                            strict=True):
            d, q = self.models.motion_step(self.window, row, act, glance)
            deltas.append(np.asarray(d, dtype=np.float64))
            covs.append(np.asarray(q, dtype=np.float64))
            self._push(row)
        delta, Q = np.sum(deltas, axis=0), np.sum(covs, axis=0)
        delta[2] = wrap_angle(delta[2])
        return delta, Q
