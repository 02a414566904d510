"""Run registered estimators over episodes, in this process or in workers (`hapticpose.parallel`).

Generic over `hapticpose.estimation.registry`: an estimator is built with
``make_estimator(name, models, seed=seed)`` and asked for ``estimate(episode, glance)``. Each
episode gets a fresh estimator and its own generator (`episode_rng`), so a run gives the same
numbers for any number of workers.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.errors import HapticposeError
from hapticpose.estimation.learned.arrays import check_array
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.registry import check_estimator_names, make_estimator
from hapticpose.estimation.trajectory import Trajectory
from hapticpose.parallel import (
    Failure,
    Outcome,
    ParallelConfig,
    path_stamp,
    process_cache,
    run_tasks,
)


class EvaluationError(HapticposeError):
    """Estimation or evaluation cannot run (no episodes, unknown or unbuilt estimator...)."""


def build_estimator(name: str, models: ModelSet, seed: int | np.random.Generator) -> Any:
    """Registry lookup with one-line errors for unknown or not-yet-built estimators.

    ``seed`` may be a Generator (`episode_rng`): the randomised estimators pass it to
    ``np.random.default_rng``, which returns a Generator unchanged.
    """
    check_estimator_names([name], EvaluationError)
    try:
        return make_estimator(name, models, seed=seed)
    except ImportError as exc:
        raise EvaluationError(f"estimator {name!r} is not available ({exc})") from None


def run_estimator(estimator: Any, episodes: Sequence[Episode], glance: bool,
                  label: str = "", progress: bool = False) -> list[Trajectory]:
    """Estimate every episode; ``ms_per_step`` of each trajectory is its wall time per row."""
    out = []
    prog = None
    if progress and len(episodes) > 1:
        from rich.console import Console
        from rich.progress import Progress

        prog = Progress(console=Console(stderr=True), transient=True)
        prog.start()
        task = prog.add_task(f"estimating ({label})", total=len(episodes))
    try:
        for ep in episodes:
            g = None
            if glance:
                if ep.pose is None:
                    raise EvaluationError(f"{ep.source or ep.name}: --glance needs the true pose "
                                          f"of row 0, this episode has none")
                g = np.array(ep.pose[0])
            t0 = time.perf_counter()
            traj = estimator.estimate(ep, glance=g)
            ms = (time.perf_counter() - t0) * 1e3 / max(len(ep), 1)
            if len(traj) != len(ep):
                raise EvaluationError(f"estimator returned {len(traj)} rows for {len(ep)} "
                                      f"rows of {ep.name}")
            out.append(replace(traj, ms_per_step=ms))
            if prog:
                prog.advance(task)
    finally:
        if prog:
            prog.stop()
    return out


def episode_rng(run_seed: int, content_hash: str) -> np.random.Generator:
    """The generator of one episode: seeded by the run's seed and the episode's content.

    ``SeedSequence([run_seed, int(content_hash, 16)])``: an episode draws the same numbers
    whichever worker runs it and whatever ran before it.
    """
    try:
        h = int(content_hash, 16)
    except ValueError:
        raise EvaluationError(f"episode content hash {content_hash!r} is not hexadecimal") \
            from None
    return np.random.default_rng(np.random.SeedSequence([int(run_seed), h]))


@dataclass(frozen=True)
class EpisodeTask:
    """One estimator on one episode, as sent to a worker (paths and options only).

    Attributes:
        models: absolute model-set directory.
        estimator: registry name.
        source: absolute episode file.
        content_hash: the episode's hash (the worker checks it read the same content).
        glance: give the true pose of row 0.
        seed: the run's seed (see `episode_rng`).
        feature_offset: (6,) added to every feature row once read (the session alignment,
            `hapticpose.estimation.alignment`), or None.
        episode: the already-loaded episode, for the in-process sequential loop only.
    """

    models: str
    estimator: str
    source: str
    content_hash: str
    glance: bool
    seed: int
    feature_offset: tuple[float, ...] | None = None
    episode: Episode | None = field(default=None, compare=False, repr=False)


def _models_key(path: str) -> tuple:
    manifest = Path(path) / "manifest.json"
    return "models", path_stamp(manifest if manifest.exists() else path)


def _cached_models(path: str) -> ModelSet:
    return process_cache(_models_key(path), lambda: ModelSet.load(path))


def worker_episode(source: str, content_hash: str, episode: Episode | None,
                   feature_offset: Sequence[float] | None,
                   error: type[HapticposeError] = HapticposeError) -> Episode:
    """The episode a task names: ``episode`` in-process, else read from ``source`` and checked.

    Args:
        source: the episode file.
        content_hash: what the run's machine read there.
        episode: the already-loaded episode (in-process runs), or None.
        feature_offset: (6,) added to every feature row (the session alignment), or None.
        error: the error class of a file whose content changed.
    """
    ep = episode
    if ep is None:
        from hapticpose.data.loader import read_any_episode

        ep = read_any_episode(Path(source))
        if ep.content_hash != content_hash:
            raise error(f"{source}: this worker reads different content than the run's machine "
                        f"(changed since the run started, or not the same shared path)")
    if feature_offset is not None:
        from hapticpose.estimation.alignment import align_episodes

        ep = align_episodes([ep], np.asarray(feature_offset))[0]
    return ep


def _task_episode(task: EpisodeTask) -> Episode:
    return worker_episode(task.source, task.content_hash, task.episode, task.feature_offset,
                          EvaluationError)


def estimate_episode(task: EpisodeTask,
                     observe: Callable[[str, Any], None] | None = None) -> Trajectory:
    """Run one `EpisodeTask` (in a worker or in this process); the estimator is built fresh.

    ``ms_per_step`` is the episode's wall time per row; ``observe(name, estimator)`` is called
    once it is built (in-process runs only: a live view's taps).
    """
    models = _cached_models(task.models)
    ep = _task_episode(task)
    est = build_estimator(task.estimator, models, episode_rng(task.seed, ep.content_hash))
    if observe is not None:
        observe(task.estimator, est)
    return run_estimator(est, [ep], task.glance, task.estimator)[0]


def episode_name(ep: Episode) -> str:
    """How reports name an episode: its file, or its name when it has none."""
    return str(ep.source or ep.name)


def estimate_all(models_dir: str, names: Sequence[str], episodes: Sequence[Episode],
                 glance: bool, seed: int, parallel: ParallelConfig,
                 models: ModelSet | None = None,
                 observe: Callable[[str, Any], None] | None = None,
                 feature_offset: np.ndarray | None = None,
                 on_interrupt: Callable[[dict[str, list[Trajectory | None]], list[Failure],
                                         int], None] | None = None
                 ) -> tuple[dict[str, list[Trajectory | None]], list[Failure]]:
    """Every estimator of ``names`` on every episode, through `hapticpose.parallel`.

    Each episode gets its own generator (`episode_rng`) and a fresh estimator, so the result is
    the same bit for bit for any ``--jobs`` or cluster (timings excepted). The tasks run episode
    by episode (every estimator of one episode, then the next), so a run stopped early has
    whole episodes to report.

    Args:
        models_dir: the model-set directory (workers load it once each).
        names: registry names.
        episodes: episodes read from files (``source`` set).
        glance: give the true pose of row 0.
        seed: the run's seed.
        parallel: backend and options.
        models: the set already loaded here (reused by the sequential loop).
        observe: called with (name, estimator) for each estimator built — only when the
            episodes run in this process (``--jobs 1``): a live view's particle taps.
        feature_offset: (6,) added to every episode's feature rows before estimation (the
            session alignment), or None.
        on_interrupt: called, when the run stops early (Ctrl-C, a signal, a failure), with the
            results and failures in the form returned and the number of leading episodes every
            estimator finished; the exception then goes on.

    Returns:
        ``({name: trajectories in episode order, None where skipped}, failures)``; a failure's
        ``index`` is the episode's index.
    """
    for ep in episodes:
        if not ep.source:
            raise EvaluationError(f"episode {ep.name} has no source file; the batch commands "
                                  f"run on episode files")
    models_dir = str(Path(models_dir).absolute())
    local = parallel.backend == "sequential"
    if local and models is not None:
        process_cache(_models_key(models_dir), lambda: models)
    check_estimator_names(names, EvaluationError)
    offset = None if feature_offset is None else tuple(
        float(v) for v in check_array("feature_offset", feature_offset, (6,)))
    tasks = [EpisodeTask(models_dir, name, str(Path(ep.source).absolute()), ep.content_hash,
                         glance, seed, offset, ep if local else None)
             for ep in episodes for name in names]
    labels = [f"{episode_name(ep)} ({name})" for ep in episodes for name in names]
    label = f"estimating ({', '.join(names)})"
    task_fn = (functools.partial(estimate_episode, observe=observe)
               if local and observe is not None else estimate_episode)
    k = len(names)

    def by_name(outcome: Outcome) -> tuple[dict[str, list[Trajectory | None]], list[Failure]]:
        out = {name: outcome.values[j::k] for j, name in enumerate(names)}
        return out, [Failure(f.index // k, f.name, f.error) for f in outcome.failures]

    stopped = None if on_interrupt is None else \
        (lambda outcome: on_interrupt(*by_name(outcome), outcome.done // k))
    outcome = run_tasks(task_fn, tasks, labels, parallel, label=label,
                        paths=[models_dir] + sorted({t.source for t in tasks}),
                        on_interrupt=stopped)
    return by_name(outcome)
