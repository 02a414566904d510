"""Offline smoother: batch Levenberg–Marquardt over an episode, covariances from `Marginals`."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.errors import HapticposeError
from hapticpose.estimation.base import Smoother
from hapticpose.estimation.contracts import EstimationModels
from hapticpose.estimation.fusion import (
    EpisodeArrays,
    FusionConfig,
    check_glance,
    fusion_config_for,
    model_arrays,
    residual_scaled,
    wrap_trajectory_mean,
)
from hapticpose.estimation.smoothers.graph import glance_on_branch, initial_poses, step_inputs
from hapticpose.estimation.trajectory import Trajectory
from hapticpose.factors.pose_factors import (
    bias_key,
    constant_key,
    glance_prior,
    pose_key,
    step_factors,
)
from hapticpose.provenance import provenance


class SmootherError(HapticposeError):
    """The smoothing problem is ill-posed (e.g. no measurement and no glance at all)."""


@dataclass(frozen=True)
class BatchSmootherConfig:
    """Batch smoother settings.

    Attributes:
        fusion: shared fusion config.
        max_iterations: Levenberg–Marquardt iteration cap (the problem is linear apart from the
            robust kernel, so a few suffice).
        relative_error_tol: LM stopping tolerance.
    """

    fusion: FusionConfig = field(default_factory=FusionConfig)
    max_iterations: int = 20
    relative_error_tol: float = 1e-6


def build_graph(arrays: EpisodeArrays, cfg: FusionConfig, glance: np.ndarray | None,
                glance_cov: np.ndarray | None = None
                ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The episode's factor graph and its linearisation point.

    Args:
        arrays: the episode's prepared arrays (T rows).
        cfg: fusion config.
        glance: (3,) prior on the first pose, or ``None``.
        glance_cov: (3, 3) its covariance (None: the fusion's glance covariance).
    """
    graph = gtsam.NonlinearFactorGraph()
    for t, inputs in enumerate(step_inputs(arrays, cfg)):
        graph.push_back(step_factors(t, inputs, cfg.robust))
    if glance is not None:
        graph.add(glance_prior(glance_on_branch(glance, arrays), cfg.prior_cov(glance_cov)))
    values = gtsam.Values()
    for t, s in enumerate(initial_poses(arrays, glance)):
        values.insert(pose_key(t), gtsam.Point3(*s))
        if cfg.bias.enabled:
            values.insert(bias_key(t), gtsam.Point3(0.0, 0.0, 0.0))
    if cfg.bias.enabled and cfg.bias.has_constant:
        values.insert(constant_key(), gtsam.Point3(0.0, 0.0, 0.0))
    return graph, values


def smooth_arrays(arrays: EpisodeArrays, cfg: BatchSmootherConfig,
                  glance: np.ndarray | None = None,
                  prior: tuple[np.ndarray, np.ndarray] | None = None,
                  glance_cov: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Smooth one episode given its model arrays.

    Args:
        arrays: prepared arrays (`hapticpose.estimation.fusion.prepare_arrays`).
        cfg: smoother config.
        glance: (3,) true pose of row 0, or ``None``.
        prior: ``(mean (3,), cov (3, 3))`` put on the first pose when the episode has neither a
            usable measurement nor a glance (every row gated), so the belief is the uninformed
            one instead of an error (default: `hapticpose.estimation.envelope.pose_prior`).
        glance_cov: (3, 3) covariance of the prior ``glance`` puts on the first pose (None:
            the fusion's glance covariance; the start prior passes its own).

    Returns:
        ``(mean (T, 3) θ wrapped, cov (T, 3, 3))``. With ``cfg.fusion.lookahead_s`` set, each
        row's from the rows up to that long after it (`smoothers.lookahead`), else from all.
    """
    from hapticpose.estimation.envelope import pose_prior

    glance = check_glance(glance)
    T = len(arrays)
    uninformed = glance is None and not np.isfinite(arrays.z).all(axis=1).any()
    if uninformed:  # no row informs any pose: the prior carried along the motion prior (exact)
        prior_mean, prior_cov = prior if prior is not None else pose_prior(None)
        mean = np.asarray(prior_mean, dtype=np.float64) + np.vstack(
            [np.zeros((1, 3)), np.cumsum(arrays.delta, axis=0)])
        cov = np.asarray(prior_cov, dtype=np.float64) + np.concatenate(
            [np.zeros((1, 3, 3)), np.cumsum(arrays.Q, axis=0)])
        return wrap_trajectory_mean(mean), 0.5 * (cov + cov.transpose(0, 2, 1))
    if cfg.fusion.lookahead_s is not None:
        from hapticpose.estimation.smoothers.lookahead import lookahead_smooth

        bounded = lookahead_smooth(arrays, cfg.fusion, None if glance is None
                                   else glance_on_branch(glance, arrays), glance_cov)
        if bounded is not None:
            return bounded
    graph, values = build_graph(arrays, cfg.fusion, glance, glance_cov)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    try:
        marginals = gtsam.Marginals(graph, result)
    except RuntimeError as exc:  # IndeterminantLinearSystem
        raise SmootherError(f"smoother covariance is undetermined: {exc}") from exc
    mean = np.empty((T, 3))
    cov = np.empty((T, 3, 3))
    for t in range(T):
        mean[t] = result.atPoint3(pose_key(t))
        cov[t] = marginals.marginalCovariance(pose_key(t))
    return wrap_trajectory_mean(mean), 0.5 * (cov + cov.transpose(0, 2, 1))


class BatchSmoother(Smoother):
    """Factor-graph smoother over a logged episode (non-causal)."""

    causal = False

    def __init__(self, models: EstimationModels, cfg: BatchSmootherConfig | None = None):
        """Args: models: a trained ``ModelSet``; cfg: smoother config."""
        self.models = models
        self.cfg = cfg or BatchSmootherConfig()

    @classmethod
    def from_models(cls, models: EstimationModels, *, seed: int = 0, **options: Any
                    ) -> BatchSmoother:
        """Build with fusion options (see `FusionConfig.from_options`).

        ``seed`` is unused: the smoother is deterministic.
        """
        from hapticpose.estimation.envelope import warn_without_envelope

        del seed
        fusion = FusionConfig.from_options(fusion_config_for(models, "smoother"), **options)
        warn_without_envelope(models)
        return cls(models, BatchSmootherConfig(fusion=fusion))

    def estimate(self, episode: Episode, glance: np.ndarray | None = None) -> Trajectory:
        """Smooth ``episode`` (models evaluated once, in one batch)."""
        from hapticpose.estimation.envelope import envelope_of, pose_prior
        from hapticpose.estimation.start_prior import start_prior_for

        start = time.perf_counter()
        arrays = model_arrays(self.models, episode, check_glance(glance), self.cfg.fusion)
        first, first_cov = glance, None
        start_prior = start_prior_for(self.models, self.cfg.fusion, glance)
        if start_prior is not None:
            predicted = start_prior.predict(episode.features, arrays.gated)
            if predicted is not None:   # a gated first row: no prior
                first, first_cov = predicted
        mean, cov = smooth_arrays(arrays, self.cfg, first, pose_prior(envelope_of(self.models)),
                                  first_cov)
        cov = residual_scaled(arrays, mean, cov, self.cfg.fusion, glance=glance is not None,
                              two_sided=True)
        ms = 1e3 * (time.perf_counter() - start) / len(episode)
        return Trajectory(mean=mean, cov=cov, ms_per_step=ms, gated=arrays.gated)


@dataclass(frozen=True)
class SmoothFileConfig:
    """``hapticpose smooth``: one logged episode file through the batch smoother.

    Attributes:
        log: episode file (published pickle or the project's store ``.npz``).
        models: trained model directory.
        out: output ``.npz`` path (default: ``<log stem>.smoothed.npz`` in the working directory).
        glance: use the logged true pose of row 0 as the initial glance.
        options: fusion options (`FusionConfig.from_options`).
    """

    log: str
    models: str
    out: str | None = None
    glance: bool = False
    options: dict = field(default_factory=dict)


def logged_glance(episode: Episode, models: EstimationModels, glance: bool, source: Any
                  ) -> np.ndarray | None:
    """The logged true pose of row 0 when the glance is asked for or the models need it.

    Raises:
        SmootherError: the glance is needed and ``episode`` (read from ``source``) has no pose.
    """
    if not (glance or models.feature_set.glance):
        return None
    if episode.pose is None:
        raise SmootherError(f"{source}: the glance needs the logged true pose of row 0, this "
                            f"episode has none")
    return np.array(episode.pose[0])


def smooth_file(cfg: SmoothFileConfig) -> dict[str, Any]:
    """Smooth one logged episode and write it to an npz (atomically).

    Arrays: ``time`` (T,), ``mean`` (T, 3) [x_mm, y_mm, θ_rad], ``cov`` (T, 3, 3), ``source``.

    Returns:
        A summary: rows, output path, wall time, and the metrics when the log has a true pose.
    """
    import io
    from pathlib import Path

    from hapticpose.data import check_output
    from hapticpose.data.loader import read_any_episode
    from hapticpose.data.store import atomic_write_bytes
    from hapticpose.estimation.metrics import summarize_errors
    from hapticpose.estimation.models import ModelSet

    path = Path(cfg.log).absolute()
    if not path.is_file():
        raise SmootherError(f"{path}: no such episode file")
    out = check_output(cfg.out or Path.cwd() / f"{path.stem}.smoothed.npz", inputs=[path],
                       models=[cfg.models])
    episode = read_any_episode(path)
    models = ModelSet.load(cfg.models)
    glance = logged_glance(episode, models, cfg.glance, path)
    smoother = BatchSmoother.from_models(models, **cfg.options)
    start = time.perf_counter()
    traj = smoother.estimate(episode, glance)
    wall_s = time.perf_counter() - start
    buf = io.BytesIO()
    arrays = {"source": np.array(str(path)), "time": episode.time, "mean": traj.mean,
              "cov": traj.cov, "gated": traj.gated}
    if episode.pose is not None:
        arrays["truth"] = episode.pose
    np.savez(buf, **arrays)
    atomic_write_bytes(out, buf.getvalue())
    summary: dict[str, Any] = {"source": str(path), "rows": len(episode), "out": str(out),
                               "wall_s": wall_s, "glance": glance is not None,
                               "provenance": provenance()}
    if episode.pose is not None:
        summary["metrics"] = summarize_errors(traj.mean, traj.cov, episode.pose,
                                              1e3 * wall_s / len(episode))
    return summary
