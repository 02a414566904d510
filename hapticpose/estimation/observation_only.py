"""The "observation" estimator: Γ alone, with the critic's R_t as its covariance (a baseline)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.estimation.base import Filter
from hapticpose.estimation.contracts import EstimationModels
from hapticpose.estimation.trajectory import Trajectory


class ObservationOnly(Filter):
    """z_t = Γ(x_{t−w+1..t}), cov = R_t from the critic. Causal; keeps a window when online."""

    causal = True

    def __init__(self, models: EstimationModels):
        self.models = models
        self._window: np.ndarray | None = None
        self._start: np.ndarray | None = None
        self._glance: np.ndarray | None = None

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
        z, r = self.models.measure(episode.features, glance)
        ms = (time.perf_counter() - t0) * 1e3 / max(len(episode), 1)
        return Trajectory(z, r, ms)

    def reset(self, glance: np.ndarray | None = None) -> None:
        """Start a new episode."""
        self._window = None
        self._start = None
        self._glance = None if glance is None else np.asarray(glance, dtype=np.float64)

    def step(self, features: np.ndarray, action: np.ndarray | None,
             time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Push one (6,) row into the window and return (z (3,), R (3, 3)) (time unused)."""
        row = np.asarray(features, dtype=np.float64).reshape(1, 6)
        if self._window is None:
            self._window = np.repeat(row, self.models.window, axis=0)
            self._start = row[0]  # the episode's first row, for a Γ relative to it
        else:
            self._window = np.vstack([self._window[1:], row])
        return self.models.measure_window(self._window, self._glance, self._start)
