"""What every online estimator shares: the learned models in, one fused pose per sample out.

A backend (particle filter, UKF, fixed-lag smoother) supplies a *core* (`OnlineCore`), a pure
state machine ``core.reset(glance)`` / ``core.step(z, R, delta, Q, gap) -> (mean, cov)`` on arrays,
and this class feeds it from the learned models: per sample for a control loop (`step`), or in
one causal model batch for a logged episode (`estimate`, the same estimates, faster).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.estimation.base import Filter, OnlineCore
from hapticpose.estimation.contracts import EstimationModels
from hapticpose.estimation.fusion import (
    EpisodeArrays,
    head_rows,
    model_arrays,
    residual_scaled,
    run_causal,
)
from hapticpose.estimation.online_inputs import OnlineModelInputs, OnlineStep, sample_features
from hapticpose.estimation.residual_scale import ResidualScaleState
from hapticpose.estimation.start_prior import StartPrior, start_prior_for
from hapticpose.estimation.trajectory import Trajectory

__all__ = ["EstimationModels", "FusedFilter", "OnlineCore", "estimate_by_steps",
           "with_start_prior"]


class FusedFilter(Filter):
    """An online estimator made of the learned models' inputs and a backend's array core.

    A backend names its ``config_class`` (a dataclass with a ``fusion: FusionConfig`` field) and
    ``core_class`` (built from that config); one whose core needs more (the particle filter's
    generator) sets ``models``, ``cfg`` and ``core`` itself and calls `_connect`.
    """

    causal = True
    config_class: type
    core_class: type
    models: EstimationModels
    cfg: Any  # an instance of config_class
    core: OnlineCore
    inputs: OnlineModelInputs

    #: whether the gate flagged the last sample passed to `step`
    last_gated: bool = False

    def __init__(self, models: EstimationModels, cfg: Any = None):
        """Args: models: a trained ``ModelSet``; cfg: settings (default: ``config_class()``)."""
        self.models = models
        self.cfg = cfg or self.config_class()
        self.core = self.core_class(self.cfg)
        self._connect()

    def _connect(self) -> None:
        from hapticpose.estimation.envelope import pose_prior, warn_without_envelope

        self.inputs = OnlineModelInputs(self.models, self.cfg.fusion)
        self.core.pose_prior = pose_prior(self.inputs.gate.envelope)
        self.scale_state: ResidualScaleState | None = None
        warn_without_envelope(self.models)

    def reset(self, glance: np.ndarray | None = None) -> None:
        """Start a new episode (``glance``: the (3,) true first pose [mm, mm, rad], if known).

        Without the glance, a set with a start prior (`hapticpose.estimation.start_prior`)
        starts the episode from it once its first rows have arrived (`step`).
        """
        self.core.reset(glance)
        self.inputs.reset(glance)
        scale = self.cfg.fusion.scale_for(glance is not None)
        self.scale_state = None if scale is None else ResidualScaleState(scale)
        self.inputs.spread_wanted = scale is not None and scale.uses_spread
        #: the start prior still to come this episode (None: the glance, none, or applied)
        self.start_prior: StartPrior | None = start_prior_for(self.models, self.cfg.fusion,
                                                                glance)
        self._start_rows: list[tuple[np.ndarray, OnlineStep]] = []

    def step(self, features: Any, action: np.ndarray | None,
             time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Fuse one sample: (6,) features or a ``HapticSample``, (2,) action (``None`` first).

        ``time_s`` (s) defaults to the sample's own time, if it has one. With a start prior to
        come, the first rows are kept; at the row that completes them the core restarts from
        the prior and replays them, so the rows before it are estimated without the prior and
        every row from it on as if the prior had been known from the start.

        Returns:
            ``(mean (3,), cov (3, 3))`` of the current pose in [mm, mm, rad].
        """
        s = self.inputs.push(features, action, time_s)
        self.last_gated = s.gated
        if self.start_prior is not None:
            self._start_rows.append((sample_features(features, time_s)[0], s))
            if len(self._start_rows) == self.start_prior.rows:
                return self._start_from_prior()
        return self._fuse(s)

    def _fuse(self, s: OnlineStep) -> tuple[np.ndarray, np.ndarray]:
        mean, cov = self.core.step(s.z, s.R, s.delta, s.Q, s.gap)
        if self.scale_state is not None:
            cov = self.scale_state.step(self._residual_measurement(s.z), s.R, mean, cov,
                                        s.gap * self.cfg.fusion.default_dt_s, s.spread)
        return mean, cov

    def _start_from_prior(self) -> tuple[np.ndarray, np.ndarray]:
        rows, self._start_rows = self._start_rows, []
        prior = self.start_prior.predict(np.array([r for r, _ in rows]),
                                         np.array([s.gated for _, s in rows]))
        self.start_prior = None
        if prior is None:  # a bad first row is never read: the episode goes on without it
            return self._fuse(rows[-1][1])
        self.core.reset(*prior)
        scale = self.cfg.fusion.scale_for(False)   # a start prior comes only without the glance
        if scale is not None:
            self.scale_state = ResidualScaleState(scale)
        for _, s in rows:
            out = self._fuse(s)
        return out

    def _residual_measurement(self, z: np.ndarray) -> np.ndarray:
        """The (3,) measurement the residual scale reads against the estimate just made."""
        return z

    def estimate(self, episode: Episode, glance: np.ndarray | None = None) -> Trajectory:
        """Run causally over ``episode``.

        The models are evaluated in one causal batch, then the core steps through the rows
        (the same estimates as calling `step` per sample).
        """
        start = time.perf_counter()
        self.reset(glance)
        arrays = model_arrays(self.models, episode, self.inputs.glance, self.cfg.fusion)

        def run(rows: EpisodeArrays) -> tuple[np.ndarray, np.ndarray]:
            mean, cov = run_causal(self.core, rows)
            return mean, residual_scaled(rows, mean, cov, self.cfg.fusion,
                                         glance=glance is not None, two_sided=False)

        mean, cov = with_start_prior(self, episode, arrays, run)
        ms = 1e3 * (time.perf_counter() - start) / len(episode)
        return Trajectory(mean=mean, cov=cov, ms_per_step=ms, gated=arrays.gated)

    def estimate_online(self, episode: Episode, glance: np.ndarray | None = None) -> Trajectory:
        """Run over ``episode`` one `step` per row, as a control loop would (models per step)."""
        return estimate_by_steps(self, episode, glance)


def with_start_prior(estimator: FusedFilter, episode: Episode, arrays: EpisodeArrays,
                     run: Callable[[EpisodeArrays], tuple[np.ndarray, ...]]
                     ) -> tuple[np.ndarray, ...]:
    """The batch form of `FusedFilter.step`'s start prior: the same rows, the same numbers.

    ``run(rows)`` runs the estimator's core causally over ``rows`` (from its current state) and
    returns per-row arrays (first axis the rows). Without a start prior to come, that is
    ``run(arrays)``. With one, the rows before it is known come from a run over them alone, and
    every later row from a run over the whole episode after the core restarted from the prior
    (the draws of a particle filter are taken in the order `step` takes them).
    """
    prior_model = estimator.start_prior
    estimator.start_prior = None
    prior = None if prior_model is None else prior_model.predict(episode.features, arrays.gated)
    if prior is None:
        return run(arrays)
    k = prior_model.rows
    head = run(head_rows(arrays, k - 1)) if k > 1 else None
    estimator.core.reset(*prior)
    full = run(arrays)
    if head is None:
        return full
    return tuple(np.concatenate([h, f[k - 1:]]) for h, f in zip(head, full, strict=True))


def estimate_by_steps(estimator: Filter, episode: Episode, glance: np.ndarray | None = None
                      ) -> Trajectory:
    """``estimator.reset(glance)``, then one ``step(features, action, time_s)`` per row.

    Any online estimator with that step API (`FusedFilter`, the control loop's
    `EstimatorProcess`); the trajectory carries the measured wall time per step and the rows the
    estimator's gate flagged (its ``last_gated`` after each step, when it has one).
    """
    estimator.reset(glance)
    T = len(episode)
    mean = np.empty((T, 3))
    cov = np.empty((T, 3, 3))
    gated = np.zeros(T, dtype=bool)
    start = time.perf_counter()
    for t in range(T):
        mean[t], cov[t] = estimator.step(episode.features[t], None if t == 0 else
                                         episode.action[t - 1], float(episode.time[t]))
        gated[t] = bool(getattr(estimator, "last_gated", False))
    ms = 1e3 * (time.perf_counter() - start) / T
    return Trajectory(mean=mean, cov=cov, ms_per_step=ms, gated=gated)
