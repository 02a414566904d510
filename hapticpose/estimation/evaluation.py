"""`estimate` and `evaluate`: run any registered estimator over episodes and score it.

The runs themselves (one fresh estimator per episode, in workers or here) are in
`hapticpose.estimation.episode_runs`; this module checks the inputs and outputs, writes the
estimate npz and scores the trajectories against the true poses.
"""

from __future__ import annotations

import io
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data import check_output, check_outputs, load_episodes, skipped_files
from hapticpose.data.episode import Episode
from hapticpose.estimation.alignment import session_offset_of
from hapticpose.estimation.episode_runs import (
    EvaluationError,
    build_estimator,
    episode_name,
    estimate_all,
    run_estimator,
)
from hapticpose.estimation.metrics import (
    CHI2_95_3DOF,
    nees,
    orientation_rmse_deg,
    position_rmse_mm,
    summarize_errors,
)
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.trajectory import Trajectory
from hapticpose.parallel import Failure, ParallelConfig
from hapticpose.provenance import provenance


@dataclass
class EstimateConfig:
    """Options of ``hapticpose estimate``."""

    models: str = ""
    data: list[str] = field(default_factory=list)
    estimator: str = "observation"
    glance: bool = False
    seed: int = 0
    out: str = ""
    skip_bad: bool = False
    #: shift the FlX readings of the episodes (taken as one new session of the set's object)
    #: onto the set's training baseline first (`hapticpose.estimation.alignment`)
    align_session: bool = False
    #: called with (name, estimator) once it is built (a live view attaches its taps here)
    observe: Callable[[str, Any], None] | None = field(default=None, compare=False)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)


@dataclass
class EvaluateConfig:
    """Options of ``hapticpose evaluate``.

    Attributes:
        json: write the result here (atomically, before any plot), or None.
        plot_every: draw a 95% ellipse every this many steps in the path plots (≥ 1).
        max_plots: at most this many episodes are plotted per estimator (0: every episode).
        skip_bad: go on without bad input files (listed in the result's ``skipped``).
        align_session: align the evaluated episodes, taken as one new session of the set's
            object, to the set's training baseline first (`hapticpose.estimation.alignment`);
            the result's ``session_offset`` is the (6,) shift added to every feature row.
        parallel: where the episodes run (`ParallelConfig`; its ``progress`` is overridden by
            ``progress``).
    """

    models: str = ""
    data: list[str] = field(default_factory=list)
    estimators: list[str] = field(default_factory=lambda: ["observation"])
    glance: bool = False
    seed: int = 0
    json: str | None = None
    plots: str | None = None
    plot_every: int = 25
    max_plots: int = 6
    progress: bool = True
    skip_bad: bool = False
    align_session: bool = False
    #: called with (name, estimator) once it is built (a live view attaches its taps here)
    observe: Callable[[str, Any], None] | None = field(default=None, compare=False)
    #: called with (name, episodes, trajectories) after each estimator (a live view logs them)
    on_result: Callable[[str, Sequence[Episode], list[Trajectory]], None] | None = field(
        default=None, compare=False)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)


def _check_glance(models: ModelSet, glance: bool) -> None:
    if models.feature_set.glance and not glance:
        raise EvaluationError(f"the models use feature set {models.feature_set.number} "
                              f"({models.feature_set.name}): pass --glance")


def _finished(failures: Sequence[Failure], finished: int, *, required: bool = False
              ) -> list[int]:
    """Indices of the first ``finished`` episodes that no estimator failed on.

    Raises:
        EvaluationError: ``required`` and there is none.
    """
    failed = {f.index for f in failures}
    keep = [i for i in range(finished) if i not in failed]
    if required and not keep:
        raise EvaluationError(f"every episode failed; first: {failures[0].name}: "
                              f"{failures[0].error}")
    return keep


def _estimate_arrays(episodes: Sequence[Episode], trajs: Sequence[Trajectory],
                     offset: np.ndarray | None) -> dict[str, np.ndarray]:
    """The estimate npz's arrays (docs/formats.md) of episodes and their trajectories."""
    offsets = np.concatenate([[0], np.cumsum([len(t) for t in trajs])]).astype(np.int64)
    arrays: dict[str, np.ndarray] = {
        "source": np.array([str(Path(ep.source).absolute()) if ep.source else ep.name
                            for ep in episodes]),
        "offsets": offsets,
        "time": np.concatenate([ep.time for ep in episodes]).astype(np.float64),
        "mean": np.concatenate([t.mean for t in trajs]).astype(np.float64),
        "cov": np.concatenate([t.cov for t in trajs]).astype(np.float64),
        "gated": np.concatenate([t.gated for t in trajs]).astype(bool),
    }
    if all(t.modes is not None for t in trajs):  # a multimodal estimator: its modes too
        for key in ("modes", "mode_weights", "mode_covs"):
            arrays[key] = np.concatenate([getattr(t, key) for t in trajs]).astype(np.float64)
    if offset is not None:
        arrays["session_offset"] = offset.astype(np.float64)
    if any(ep.pose is not None for ep in episodes):
        arrays["truth"] = np.concatenate(
            [ep.pose if ep.pose is not None else np.full((len(ep), 3), np.nan)
             for ep in episodes]).astype(np.float64)
    return arrays


def estimate(cfg: EstimateConfig) -> dict[str, Any]:
    """Estimate every episode below ``cfg.data`` and write the estimate npz (docs/formats.md).

    The output is checked before anything is loaded (`hapticpose.data.check_output`).
    """
    from hapticpose.data.store import atomic_write_bytes

    out_path = check_output(cfg.out, inputs=cfg.data, models=[cfg.models])
    models = ModelSet.load(cfg.models)
    _check_glance(models, cfg.glance)
    result = load_episodes(cfg.data, skip_bad=cfg.skip_bad)
    episodes = result.episodes
    if not episodes:
        raise EvaluationError(f"no episodes below {', '.join(cfg.data)}")
    offset = session_offset_of(models, episodes, cfg.models) if cfg.align_session else None
    asked = len(episodes)

    def write(per_name: dict[str, list[Trajectory | None]], failures: list[Failure],
              finished: int, interrupted: bool = False) -> tuple[list[Episode], int]:
        keep = _finished(failures, finished, required=True)
        done = [episodes[i] for i in keep]
        arrays = _estimate_arrays(done, [per_name[cfg.estimator][i] for i in keep], offset)
        if interrupted:
            arrays["interrupted"] = np.array(True)
            arrays["episodes_asked"] = np.array(asked, dtype=np.int64)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(out_path, buf.getvalue())
        return done, int(arrays["offsets"][-1])

    def keep_finished(per_name: dict[str, list[Trajectory | None]], failures: list[Failure],
                      finished: int) -> None:
        # a run stopped by Ctrl-C, a signal or a failure keeps the episodes it finished
        if not _finished(failures, finished):
            return
        done, _ = write(per_name, failures, finished, interrupted=True)
        print(f"hapticpose: the run stopped after {len(done)} of {asked} episodes; their "
              f"estimates: {out_path}", file=sys.stderr)

    per_name, failures = estimate_all(cfg.models, [cfg.estimator], episodes, cfg.glance,
                                      cfg.seed, cfg.parallel, models, observe=cfg.observe,
                                      feature_offset=offset, on_interrupt=keep_finished)
    episodes, rows = write(per_name, failures, asked)
    return {"episodes": len(episodes), "rows": rows, "out": cfg.out,
            "bad_files": len(result.errors), "skipped": skipped_files(result.errors),
            "skipped_episodes": [{"episode": f.name, "error": f.error} for f in failures],
            **({} if offset is None else {"session_offset": offset.tolist()})}


def evaluation_episodes(models: ModelSet, paths: Sequence[str], *, skip_bad: bool = False,
                        skipped: list | None = None) -> tuple[list[Episode], int]:
    """Episodes below ``paths`` with a true pose, minus those the models were fitted on.

    Args:
        models: the model set whose training episodes (`ModelSet.training_hashes`) are excluded.
        paths: episode files or folders, read with `load_episodes`.
        skip_bad: go on without bad files, appending their `DatasetError` to ``skipped``.
        skipped: a list the bad files' errors are appended to, or None.

    Returns:
        ``(episodes, excluded)``.
    """
    result = load_episodes(list(paths), skip_bad=skip_bad)
    if skipped is not None:
        skipped.extend(result.errors)
    used = models.training_hashes()
    keep = [ep for ep in result.episodes if ep.pose is not None and ep.content_hash not in used]
    excluded = sum(1 for ep in result.episodes if ep.content_hash in used)
    return keep, excluded


def score(trajs: Sequence[Trajectory], episodes: Sequence[Episode]) -> dict[str, float]:
    """Pooled metrics (docs/formats.md) of trajectories against the episodes' true poses."""
    mean = np.concatenate([t.mean for t in trajs])
    cov = np.concatenate([t.cov for t in trajs])
    truth = np.concatenate([ep.pose for ep in episodes])
    rows = max(len(truth), 1)
    ms = sum(t.ms_per_step * len(t) for t in trajs) / rows
    out = summarize_errors(mean, cov, truth, ms)
    out["gated_rows"] = int(sum(int(t.gated.sum()) for t in trajs))
    if trajs and all(t.modes is not None for t in trajs):
        from hapticpose.estimation.metrics import mixture_log_likelihood

        out["loglik_modes"] = mixture_log_likelihood(
            np.concatenate([t.modes for t in trajs]),
            np.concatenate([t.mode_weights for t in trajs]),
            np.concatenate([t.mode_covs for t in trajs]), truth)
    out["within_episode_rmse_mm"] = within_episode_rmse_mm(
        [t.mean for t in trajs], [ep.pose for ep in episodes])
    return out


def episode_scores(trajs: Sequence[Trajectory], episodes: Sequence[Episode]
                   ) -> list[dict[str, Any]]:
    """Per episode, in ``episodes``' order: its figures and its share of the pooled error.

    A pooled NEES or coverage can be carried by one episode the estimator got confidently
    wrong; ``nees_share`` (the episode's summed NEES over every episode's) and ``rows_share``
    say where, and ``position_share`` the same for the squared position error.

    Returns:
        ``[{"episode", "rows", "rows_share", "position_rmse_mm", "orientation_rmse_deg",
        "nees", "coverage95", "nees_share", "position_share", "gated_rows"}]``.
    """
    per = []
    for traj, ep in zip(trajs, episodes, strict=True):
        n = nees(traj.mean, traj.cov, ep.pose)
        per.append((ep, traj, n, float(np.sum(np.sum((traj.mean[:, :2] - ep.pose[:, :2]) ** 2,
                                                       axis=1)))))
    rows = max(sum(len(ep) for ep, *_ in per), 1)
    total_nees = max(sum(float(n.sum()) for _, _, n, _ in per), np.finfo(float).tiny)
    total_sq = max(sum(sq for *_, sq in per), np.finfo(float).tiny)
    return [{"episode": episode_name(ep), "rows": len(ep), "rows_share": len(ep) / rows,
             "position_rmse_mm": position_rmse_mm(traj.mean, ep.pose),
             "orientation_rmse_deg": orientation_rmse_deg(traj.mean, ep.pose),
             "nees": float(np.mean(n)), "coverage95": float(np.mean(n <= CHI2_95_3DOF)),
             "nees_share": float(n.sum()) / total_nees, "position_share": sq / total_sq,
             "gated_rows": int(traj.gated.sum())}
            for ep, traj, n, sq in per]


#: bootstrap resamples of the scored episodes behind `paired_differences`
PAIRED_RESAMPLES = 2000


def paired_differences(per_episode: dict[str, list[dict[str, Any]]], seed: int,
                       resamples: int = PAIRED_RESAMPLES) -> dict[str, Any] | None:
    """Each estimator's pooled position RMSE against the most accurate one's, with its spread.

    Two estimators scored on the same few dozen episodes differ by an amount that the choice of
    episodes alone moves: a pooled RMSE is dominated by its worst episodes. The paired
    bootstrap draws the episodes with replacement (the same draw for every estimator) and
    recomputes the difference, so its standard deviation is how much that difference would
    move on another set of as many episodes like these.

    Args:
        per_episode: `episode_scores` records per estimator, the same episodes in the same
            order for every estimator.
        seed: seed of the resampling (same seed, same figures).
        resamples: bootstrap draws.

    Returns:
        None with fewer than two estimators or episodes; else ``{"reference", "episodes",
        "resamples", "seed", "estimators": {name: {"position_rmse_difference_mm",
        "bootstrap_sd_mm", "interval90_mm", "episodes_better"}}}`` for every estimator but the
        reference (the lowest pooled position RMSE); a positive difference is less accurate.
    """
    names = list(per_episode)
    if len(names) < 2:
        return None
    rows = np.array([e["rows"] for e in per_episode[names[0]]], dtype=np.float64)
    n = rows.size
    if n < 2:
        return None
    sq, per_rmse = {}, {}
    for name in names:
        records = per_episode[name]
        if [e["episode"] for e in records] != [e["episode"] for e in per_episode[names[0]]]:
            raise ValueError(f"paired_differences: {name!r} was scored on other episodes")
        per_rmse[name] = np.array([e["position_rmse_mm"] for e in records], dtype=np.float64)
        sq[name] = per_rmse[name] ** 2 * rows
    pooled = {name: float(np.sqrt(sq[name].sum() / rows.sum())) for name in names}
    reference = min(names, key=lambda k: pooled[k])
    draws = np.random.default_rng(seed).integers(0, n, size=(int(resamples), n))
    drawn_rows = rows[draws].sum(axis=1)
    ref_boot = np.sqrt(sq[reference][draws].sum(axis=1) / drawn_rows)
    out: dict[str, Any] = {}
    for name in names:
        if name == reference:
            continue
        boot = np.sqrt(sq[name][draws].sum(axis=1) / drawn_rows) - ref_boot
        out[name] = {"position_rmse_difference_mm": pooled[name] - pooled[reference],
                     "bootstrap_sd_mm": float(np.std(boot, ddof=1)),
                     "interval90_mm": [float(v) for v in np.percentile(boot, [5.0, 95.0])],
                     "episodes_better": int(np.sum(per_rmse[name] < per_rmse[reference]))}
    return {"reference": reference, "episodes": int(n), "resamples": int(resamples),
            "seed": int(seed), "estimators": out}


def within_episode_rmse_mm(means: Sequence[np.ndarray], truths: Sequence[np.ndarray]) -> float:
    """Position RMSE left after removing each episode's own mean error (mm).

    What an estimator could reach if it knew each episode's constant offset: the gap to the
    pooled RMSE is the part of the error that stays the same through an episode, which fusing
    more rows of the same episode cannot remove without the glance.

    Args:
        means: per episode, (T, 3) estimates.
        truths: per episode, (T, 3) true poses.
    """
    sq, rows = 0.0, 0
    for mean, truth in zip(means, truths, strict=True):
        err = np.asarray(mean, dtype=np.float64)[:, :2] - np.asarray(truth)[:, :2]
        if len(err):
            sq += float(np.sum((err - err.mean(axis=0)) ** 2))
            rows += len(err)
    return float(np.sqrt(sq / rows)) if rows else 0.0


def score_estimators(models: ModelSet, names: Sequence[str], episodes: Sequence[Episode],
                     seed: int, progress: bool = False) -> dict[str, dict[str, float]]:
    """`score` of each estimator of ``names`` on ``episodes``, run in this process.

    The glance is given when the feature set needs it; the uncalibrated-set warnings are
    silenced (a before/after comparison scores such a set on purpose).
    """
    import warnings

    glance = bool(models.feature_set.glance)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for name in names:
            est = build_estimator(name, models, seed)
            out[name] = score(run_estimator(est, episodes, glance, name, progress=progress),
                              episodes)
    return out


def evaluate(cfg: EvaluateConfig) -> dict[str, Any]:
    """Evaluate each estimator on the held-out episodes below ``cfg.data``.

    Returns:
        ``{"features", "episodes", "rows", "excluded", "results": {name: metrics},
        "per_episode": {name: [episode_scores record]}, "paired": paired_differences or
        None}`` (docs/formats.md).
    """
    if cfg.plot_every < 1 or cfg.max_plots < 0:
        raise EvaluationError(f"--plot-every must be >= 1 and --plot-episodes >= 0, got "
                              f"{cfg.plot_every} and {cfg.max_plots}")
    json_path, plots_path = check_outputs([("--json", cfg.json, "file"),
                                           ("--plots", cfg.plots, "dir")],
                                          inputs=cfg.data, models=[cfg.models])
    models = ModelSet.load(cfg.models)
    _check_glance(models, cfg.glance)
    bad: list = []
    episodes, excluded = evaluation_episodes(models, cfg.data, skip_bad=cfg.skip_bad, skipped=bad)
    if not episodes:
        raise EvaluationError(f"no held-out episodes with a true pose below "
                              f"{', '.join(cfg.data)} ({excluded} excluded as training data)")
    offset = session_offset_of(models, episodes, cfg.models) if cfg.align_session else None
    from dataclasses import replace

    parallel = replace(cfg.parallel, progress=cfg.progress)

    def report(per_name: dict[str, list[Trajectory | None]], failures: list[Failure],
               finished: int) -> tuple[dict[str, Any], list[Episode], dict[str, list]]:
        # an episode one estimator failed on is dropped for all, so the scores stay comparable
        keep = _finished(failures, finished, required=True)
        kept = [episodes[i] for i in keep]
        results: dict[str, Any] = {}
        all_trajs: dict[str, list[Trajectory]] = {}
        for name in cfg.estimators:
            all_trajs[name] = [per_name[name][i] for i in keep]
            results[name] = score(all_trajs[name], kept)
        out = {"features": models.feature_set.number, "episodes": len(kept),
               "rows": int(sum(len(ep) for ep in kept)), "excluded": excluded,
               "glance": cfg.glance, "results": results,
               "per_episode": {name: episode_scores(all_trajs[name], kept)
                               for name in cfg.estimators}}
        out["paired"] = paired_differences(out["per_episode"], cfg.seed)
        out["provenance"] = provenance()
        if offset is not None:
            out["session_offset"] = offset.tolist()
        if bad:
            out["skipped"] = skipped_files(bad)
        if failures:
            out["skipped_episodes"] = [{"episode": f.name, "error": f.error} for f in failures]
        return out, kept, all_trajs

    def keep_finished(per_name: dict[str, list[Trajectory | None]], failures: list[Failure],
                      finished: int) -> None:
        # a run stopped by Ctrl-C, a signal or a failure keeps the episodes it finished
        if json_path is None or not _finished(failures, finished):
            return
        partial = report(per_name, failures, finished)[0] | {"interrupted": True,
                                                             "episodes_asked": len(episodes)}
        from hapticpose.data.store import atomic_write_json

        atomic_write_json(json_path, partial, sort_keys=False)
        print(f"hapticpose: the run stopped after {partial['episodes']} of {len(episodes)} "
              f"episodes; their report: {json_path}", file=sys.stderr)

    per_name, failures = estimate_all(cfg.models, cfg.estimators, episodes, cfg.glance,
                                      cfg.seed, parallel, models, observe=cfg.observe,
                                      feature_offset=offset, on_interrupt=keep_finished)
    out, episodes, all_trajs = report(per_name, failures, len(episodes))
    if cfg.on_result is not None:
        for name, trajs in all_trajs.items():
            cfg.on_result(name, episodes, trajs)
    if json_path is not None:  # the small report first: an interrupted plot run keeps it
        from hapticpose.data.store import atomic_write_json

        atomic_write_json(json_path, out, sort_keys=False)
    if plots_path is not None:
        from hapticpose.estimation.plots import plot_trajectories

        for name, trajs in all_trajs.items():
            plot_trajectories(plots_path / name, episodes, trajs, name,
                              every=cfg.plot_every,
                              max_episodes=cfg.max_plots or len(episodes))
    return out
