"""``--rerun`` / ``--rerun-save FILE.rrd`` for ``estimate``, ``evaluate``, ``reach``, ``record``.

Parsing and the glue between the commands' results and `hapticpose.viz.rerun_view.RerunView`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose._cli.common import CliError

#: Particles kept per step for the view (a stride through the filter's set).
PARTICLES_SHOWN = 64


def add_rerun_args(p: argparse.ArgumentParser) -> None:
    """Add ``--rerun`` and ``--rerun-save`` to a command."""
    p.add_argument("--rerun", action="store_true",
                   help="stream to a Rerun viewer (spawned, or the one already running); needs "
                        "the viz extra: pip install -e '.[viz]'")
    p.add_argument("--rerun-save", default=None, metavar="FILE.rrd",
                   help="write a Rerun recording to FILE.rrd (open it with: rerun FILE.rrd)")


def open_view(args: argparse.Namespace, name: str) -> Any:
    """The `RerunView` the options ask for, or ``None``; checked before the command's work."""
    save = getattr(args, "rerun_save", None)
    if not getattr(args, "rerun", False) and save is None:
        return None
    if save is not None:
        target = Path(save)
        if target.is_dir():
            raise CliError(f"{target}: --rerun-save takes a file name (FILE.rrd), this is a folder")
        if not target.parent.exists():
            raise CliError(f"{target.parent}: --rerun-save folder does not exist")
    from hapticpose.viz.rerun_view import RerunView

    return RerunView(f"hapticpose {name}", spawn=save is None, save=save)


class ParticleTap:
    """Keeps a subsample of a particle filter's particles at every step, in row order."""

    def __init__(self, shown: int = PARTICLES_SHOWN):
        self.shown = shown
        self.steps: dict[str, list[np.ndarray]] = {}

    def attach(self, name: str, estimator: Any) -> None:
        """Tap ``estimator`` when it is a particle filter (other estimators have no particles)."""
        from hapticpose.estimation.filters.particle import ParticleFilter

        if isinstance(estimator, ParticleFilter):
            kept = self.steps.setdefault(name, [])

            def hook(particles: np.ndarray, _log_weights: np.ndarray) -> None:
                stride = max(1, len(particles) // self.shown)
                kept.append(np.array(particles[::stride][:self.shown, :2], dtype=np.float32))

            estimator.core.step_hook = hook

    def per_episode(self, name: str, lengths: Sequence[int]) -> list[np.ndarray | None]:
        """The tapped particles split by episode, or ``None`` per episode when they do not fit.

        They do not fit when the estimator ran in other processes, or skipped the tap.
        """
        kept = self.steps.get(name, [])
        if len(kept) != sum(lengths) or not kept:
            return [None] * len(lengths)
        out, start = [], 0
        for n in lengths:
            out.append(np.stack(kept[start:start + n]))
            start += n
        return out


def log_estimate_file(view: Any, npz: str, tap: ParticleTap | None, estimator: str) -> None:
    """Log every episode of an estimate npz with its source features (when the file exists)."""
    from hapticpose.data.errors import DatasetError
    from hapticpose.data.loader import read_any_episode
    from hapticpose.export import read_estimate_npz

    est = read_estimate_npz(npz)
    lengths = np.diff(est.offsets).tolist()
    particles = tap.per_episode(estimator, lengths) if tap else [None] * len(lengths)
    for e, source in enumerate(est.source):
        rows = est.rows(e)
        try:
            features = read_any_episode(Path(source)).features
        except DatasetError:
            features = None
        features = features if features is not None and len(features) == lengths[e] else None
        view.log_episode(f"{estimator}: {e:04d} {source}", est.time[rows], features,
                         None if est.truth is None else est.truth[rows], est.mean[rows],
                         est.cov[rows], particles[e])


def trajectory_logger(view: Any, tap: ParticleTap | None):  # noqa: ANN201
    """An ``on_result`` callback for `evaluate` that logs each estimator's trajectories."""
    def log(name: str, episodes: Sequence[Any], trajs: Sequence[Any]) -> None:
        particles = tap.per_episode(name, [len(ep) for ep in episodes]) if tap else \
            [None] * len(episodes)
        for ep, tr, parts in zip(episodes, trajs, particles, strict=True):
            view.log_episode(f"{name}: {ep.source or ep.name}", ep.time, ep.features, ep.pose,
                             tr.mean, tr.cov, parts)
    return log


def log_reaches(view: Any, controller: str, outcomes: Sequence[Any]) -> None:
    """Log every reach's goal, true and estimated path and ellipses."""
    for i, o in enumerate(outcomes):
        view.log_reach(f"{controller} reach {i}: {o.end}, goal error {o.goal_error_mm:.1f} mm",
                       o.goal_mm, o.true_pose, o.mean, o.cov, o.tolerance_mm)


class SampleLogger:
    """An ``on_sample`` hook for the recorder: streams each sample as it is recorded."""

    def __init__(self, view: Any, hand: Any):
        self.view = view
        self.hand = hand
        self._last_t: float | None = None

    def __call__(self, sample: Any, _action: np.ndarray) -> None:
        if self._last_t is not None and sample.time < self._last_t:  # a new episode began
            self.view.end_episode(self._last_t)
        self._last_t = sample.time
        self.view.log_sample(sample.time, sample.features, self.hand.true_pose())
