"""The "observation" estimator: Γ alone, with the critic's R_t as its covariance (a baseline)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.estimation import gating
from hapticpose.estimation.base import Filter
from hapticpose.estimation.contracts import EstimationModels
from hapticpose.estimation.envelope import (
    envelope_of,
    gated_motion_cov,
    pose_prior,
    warn_without_envelope,
)
from hapticpose.estimation.fusion import FusionConfig
from hapticpose.estimation.online_inputs import sample_features
from hapticpose.estimation.trajectory import Trajectory


class ObservationOnly(Filter):
    """z_t = Γ(x_{t−w+1..t}), cov = R_t from the critic. Causal; keeps a window when online.

    Rows whose window holds a gated sample (`hapticpose.estimation.gating`) have no measurement:
    the estimate holds the last one with its covariance growing by one step of the training pose
    change per row (`gated_motion_cov`; the uninformed pose prior before the first one).
    """

    causal = True

    def __init__(self, models: EstimationModels):
        self.models = models
        self.gate = gating.OnlineGate(envelope_of(models), gating.gate_config_for(models))
        self.growth = gated_motion_cov(self.gate.envelope, FusionConfig().unknown_motion_cov)
        self.prior = pose_prior(self.gate.envelope)
        warn_without_envelope(models)
        self.reset(None)

    @classmethod
    def from_models(cls, models: EstimationModels, *, seed: int = 0, **options: Any
                    ) -> ObservationOnly:
        """Build from a `ModelSet` (``seed`` and options are unused: it is deterministic)."""
        if options:
            raise TypeError(f"observation estimator takes no options, got {sorted(options)}")
        return cls(models)

    def estimate(self, episode: Episode, glance: np.ndarray | None = None) -> Trajectory:
        """Batch over the whole episode (causal: row t uses rows ≤ t)."""
        t0 = time.perf_counter()
        gate = gating.gate_episode(episode.features, episode.action, episode.time,
                                   self.gate.envelope, self.gate.cfg)
        z, r = self.models.measure(gating.sanitized(episode.features, gate.row_bad), glance)
        if gate.row_bad.any():
            missing = gating.affected(gate.row_bad, int(self.models.window))
            z, r = np.array(z, dtype=np.float64), np.array(r, dtype=np.float64)
            last: tuple[np.ndarray, np.ndarray] | None = None
            held = 0
            for t in range(len(episode)):
                if not missing[t]:
                    last = (z[t].copy(), r[t].copy())
                    held = 0
                    continue
                held += 1
                z[t], r[t] = (self.prior if last is None else
                              (last[0], last[1] + held * self.growth))
        ms = (time.perf_counter() - t0) * 1e3 / max(len(episode), 1)
        return Trajectory(z, r, ms, gate.gated)

    def reset(self, glance: np.ndarray | None = None) -> None:
        """Start a new episode."""
        self._window: np.ndarray | None = None
        self._start: np.ndarray | None = None
        self._glance = None if glance is None else np.asarray(glance, dtype=np.float64)
        self._clean: int | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._held = 0
        self.last_gated = False
        self.gate.reset()

    def step(self, features: np.ndarray, action: np.ndarray | None,
             time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Push one (6,) row into the window and return (z (3,), R (3, 3)).

        A gated row is not pushed; while the window still holds one, the last estimate is held
        with a growing covariance.
        """
        features, time_s = sample_features(features, time_s)
        verdict = self.gate.step(features, action, time_s)
        self.last_gated = verdict.gated
        if not verdict.row_bad:
            row = features.reshape(1, 6)
            if self._window is None:
                self._window = np.repeat(row, self.models.window, axis=0)
                self._start = row[0]  # the episode's first row, for a Γ relative to it
            else:
                self._window = np.vstack([self._window[1:], row])
            if self._clean is not None:
                self._clean += 1
        else:
            self._clean = 0
        if self._window is not None and (self._clean is None
                                         or self._clean >= self.models.window):
            z, r = self.models.measure_window(self._window, self._glance, self._start)
            self._last, self._held = (np.asarray(z, float), np.asarray(r, float)), 0
            return self._last[0].copy(), self._last[1].copy()
        self._held += 1
        if self._last is None:
            return self.prior[0].copy(), self.prior[1].copy()
        return self._last[0].copy(), self._last[1] + self._held * self.growth
