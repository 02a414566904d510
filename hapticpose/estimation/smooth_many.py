"""``hapticpose smooth`` over several logs or folders: one smoothed npz per episode in ``--out``.

The episodes are de-duplicated by content like every loader, run through `hapticpose.parallel`
(``--jobs`` / ``--scheduler``) and written here in input order, each output mirroring its
file's place below the folder it was found in. Every output has the arrays of the single-file
form (`hapticpose.estimation.smoothers.batch.smooth_file`).
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.errors import HapticposeError
from hapticpose.parallel import ParallelConfig, path_stamp, process_cache, run_tasks

#: Suffix of every smoothed output file.
SMOOTHED_SUFFIX = ".smoothed.npz"


class SmoothRunError(HapticposeError):
    """A multi-log smoothing run cannot start or finish (no episodes, clashing outputs...)."""


@dataclass(frozen=True)
class SmoothManyConfig:
    """Options of ``hapticpose smooth LOG|DIR ... --out DIR``.

    Attributes:
        logs: episode files and folders (published layout or stores), searched recursively.
        models: trained model directory.
        out: output directory (created); ``<rel>/<stem>.smoothed.npz`` per episode.
        glance: use each log's true pose of row 0 as the initial glance.
        options: fusion options (`FusionConfig.from_options`).
        align_session: the logs are one new recording session of the set's object: shift their
            FlX readings onto the set's training baseline first (`hapticpose.estimation.
            alignment`); every output then holds the (6,) ``session_offset`` it added.
        parallel: where the episodes run.
    """

    logs: tuple[str, ...]
    models: str
    out: str
    glance: bool = False
    options: dict = field(default_factory=dict)
    align_session: bool = False
    parallel: ParallelConfig = field(default_factory=ParallelConfig)


@dataclass(frozen=True)
class SmoothTask:
    """One episode file to smooth (paths and options only; ``episode`` only in-process)."""

    source: str
    content_hash: str
    models: str
    glance: bool
    options: tuple[tuple[str, Any], ...] = ()
    #: (6,) added to every feature row once read (the session alignment), or None
    feature_offset: tuple[float, ...] | None = None
    episode: Episode | None = field(default=None, compare=False, repr=False)


def _models(path: str) -> Any:
    from hapticpose.estimation.models import ModelSet

    manifest = Path(path) / "manifest.json"
    key = ("models", path_stamp(manifest if manifest.exists() else path))
    return process_cache(key, lambda: ModelSet.load(path))


def smoothed_arrays(path: str, episode: Episode, mean: np.ndarray, cov: np.ndarray,
                    gated: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of a smoothed npz: source, time (T,), mean (T, 3), cov (T, 3, 3), gated, truth.

    Truth (T, 3) only when the log has a pose.
    """
    arrays = {"source": np.array(str(path)), "time": episode.time, "mean": mean, "cov": cov,
              "gated": gated}
    if episode.pose is not None:
        arrays["truth"] = episode.pose
    return arrays


def smooth_episode(task: SmoothTask) -> dict[str, Any]:
    """Smooth one episode (in a worker or here): its npz bytes, rows and wall time."""
    from hapticpose.estimation.episode_runs import worker_episode
    from hapticpose.estimation.smoothers.batch import BatchSmoother, logged_glance

    models = _models(task.models)
    ep = worker_episode(task.source, task.content_hash, task.episode, task.feature_offset,
                        SmoothRunError)
    glance = logged_glance(ep, models, task.glance, task.source)
    smoother = BatchSmoother.from_models(models, **dict(task.options))
    start = time.perf_counter()
    traj = smoother.estimate(ep, glance)
    wall_s = time.perf_counter() - start
    buf = io.BytesIO()
    arrays = smoothed_arrays(task.source, ep, traj.mean, traj.cov, traj.gated)
    if task.feature_offset is not None:
        arrays["session_offset"] = np.asarray(task.feature_offset, dtype=np.float64)
    np.savez(buf, **arrays)
    return {"npz": buf.getvalue(), "rows": len(ep), "wall_s": wall_s}


def output_paths(logs: tuple[str, ...], sources: list[str], out: Path) -> list[Path]:
    """Where each source's output goes: its path below the folder it came from, under ``out``.

    Raises:
        SmoothRunError: two sources map to the same output.
    """
    roots = [Path(p).absolute() for p in logs]
    outs: list[Path] = []
    seen: dict[Path, str] = {}
    for src in sources:
        s = Path(src)
        rel = Path(s.name)
        for root in roots:
            if root.is_dir() and s.is_relative_to(root):
                rel = s.relative_to(root)
                break
        stem = rel.name[:-len(".npz")] if rel.name.endswith(".npz") else rel.stem
        dest = out / rel.parent / f"{stem}{SMOOTHED_SUFFIX}"
        if dest in seen:
            raise SmoothRunError(f"{src} and {seen[dest]} would both be written to {dest}; "
                                 f"smooth them into different --out folders")
        seen[dest] = src
        outs.append(dest)
    return outs


def smooth_files(cfg: SmoothManyConfig) -> dict[str, Any]:
    """Smooth every episode below ``cfg.logs`` into ``cfg.out`` (atomically, one npz each).

    Returns:
        A summary: episodes, rows, out, wall_s, bad_files, skipped and the files written.

    Raises:
        SmoothRunError: no episodes, clashing outputs, or ``out`` is a file.
        hapticpose.parallel.TaskError: an episode failed (without ``skip_bad``).
    """
    from hapticpose.data import load_episodes
    from hapticpose.data.store import atomic_write_bytes

    out = Path(cfg.out).absolute()
    if out.exists() and not out.is_dir():
        raise SmoothRunError(f"{out}: --out must be a directory when smoothing several logs")
    models_dir = str(Path(cfg.models).absolute())
    if not Path(models_dir).is_dir():
        raise SmoothRunError(f"{models_dir}: no such model directory")
    result = load_episodes(list(cfg.logs))
    episodes = result.episodes
    if not episodes:
        raise SmoothRunError(f"no episodes below {', '.join(cfg.logs)}")
    sources = [str(Path(ep.source).absolute()) for ep in episodes]
    dests = output_paths(cfg.logs, sources, out)
    inputs = set(sources)
    for d in dests:
        if str(d) in inputs:
            raise SmoothRunError(f"{d}: the output would overwrite an input")
    offset = None
    if cfg.align_session:
        from hapticpose.estimation.alignment import session_offset_of

        offset = tuple(float(v) for v in session_offset_of(_models(models_dir), episodes,
                                                           cfg.models))
    local = cfg.parallel.backend == "sequential"
    opts = tuple(sorted(cfg.options.items()))
    tasks = [SmoothTask(src, ep.content_hash, models_dir, cfg.glance, opts, offset,
                        ep if local else None) for src, ep in zip(sources, episodes, strict=True)]
    start = time.perf_counter()
    outcome = run_tasks(smooth_episode, tasks, sources, cfg.parallel, label="smoothing",
                        paths=[models_dir] + sources)
    wall_s = time.perf_counter() - start
    rows = 0
    written = []
    for dest, value in zip(dests, outcome.values, strict=True):
        if value is None:
            continue
        atomic_write_bytes(dest, value["npz"])
        rows += value["rows"]
        written.append(str(dest))
    return {"episodes": len(written), "rows": rows, "out": str(out), "wall_s": wall_s,
            "bad_files": len(result.errors), "files": written,
            "skipped": [{"episode": f.name, "error": f.error} for f in outcome.failures],
            **({} if offset is None else {"session_offset": list(offset)})}
