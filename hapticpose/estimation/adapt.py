"""`adapt`: fine-tune a model set on a few labelled episodes of a new session or object.

How the k labelled episodes are used (`split_adaptation`): ordered by a seeded permutation of
their content hashes, the first ``max(1, round(k · holdout_fraction))`` are *held out* and the
rest are *fitted*:

    fitted     Γ, the critic, the transition model and the odometry prior are fine-tuned on
               them, each pulled toward the base weights by an L2 penalty (`fine_tune_network`)
               — a local GP Γ adds their rows to its neighbour set instead
    held out   early stopping and the choice of the pull strength (the base weights are a
               candidate, so a component is kept unchanged when fine-tuning does not help on
               them); with the base's own *validation* and *test* episodes (when they can be
               read; no network of the base was fitted on them), the critic's per-axis
               scale, the motion prior's σ factors and the estimators' calibration
               (`fit_calibration`) — one or two new episodes alone cannot show how much
               episodes differ, which the calibration's cross-fit needs

With a single held-out episode the pull strength and the epoch count are chosen instead by
leave-one-episode-out over all k episodes (`selection_folds`, `fine_tune_network_folds`): one
episode is too few to choose between fine-tuned candidates and the base.

The envelope is the base's widened to cover the new episodes, so the new session is not gated
as out of range. The adapted set names its parent in ``base`` and records the adaptation in
``training.adaptation``; the base set is never modified.
"""

from __future__ import annotations

import copy
import dataclasses
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.errors import HapticposeError
from hapticpose.estimation.learned.fitting import FitConfig
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.motion import GammaDifferenceMotion, OdometryMotionPrior
from hapticpose.estimation.observation.gp import LocalGPObservationModel
from hapticpose.estimation.observation.neural import NeuralObservationModel
from hapticpose.estimation.transition.mlp import MLPTransition

#: Fewest labelled episodes: one to fine-tune on and one to stop and calibrate on.
MIN_EPISODES = 2


class AdaptError(HapticposeError):
    """Adaptation cannot run (too few or unlabelled episodes, another feature set, bad --out)."""


def _default_fit() -> FitConfig:
    # no weight decay: the pull is toward the base weights, not toward zero
    return FitConfig(epochs=20, batch_size=128, lr=1e-3, weight_decay=0.0, patience=4)


@dataclass(frozen=True)
class AdaptConfig:
    """How `adapt_set` fine-tunes.

    Attributes:
        strengths: candidate L2 pull strengths λ (penalty λ · Σ (θ − θ_base)² added to each
            component's training loss); chosen per component on the held-out episodes.
        fit: optimiser settings of every fine-tuning run.
        holdout_fraction: share of the episodes held out (at least one, at most k − 1).
        seed: orders the episodes and seeds every run (same seed, same set).
        calibrate: re-fit the estimators' calibration on the held-out episodes.
        min_selection_episodes: with fewer held-out episodes than this, the pull strength and
            the epoch count are chosen by leave-one-episode-out over all k episodes
            (`selection_folds`) instead of early stopping on the held-out ones.
    """

    strengths: tuple[float, ...] = (1.0, 0.1, 0.01)
    fit: FitConfig = field(default_factory=_default_fit)
    holdout_fraction: float = 0.25
    seed: int = 0
    calibrate: bool = True
    min_selection_episodes: int = 2

    def __post_init__(self) -> None:
        if not self.strengths or any(not np.isfinite(s) or s <= 0 for s in self.strengths):
            raise AdaptError(f"AdaptConfig: strengths must be finite and > 0, got "
                             f"{self.strengths}")
        if isinstance(self.min_selection_episodes, bool) or \
                not isinstance(self.min_selection_episodes, int) or self.min_selection_episodes < 0:
            raise AdaptError(f"AdaptConfig: min_selection_episodes must be an int >= 0, got "
                             f"{self.min_selection_episodes!r}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise AdaptError(f"AdaptConfig: holdout_fraction must be in (0, 1), got "
                             f"{self.holdout_fraction}")


def split_adaptation(episodes: Sequence[Episode], cfg: AdaptConfig
                     ) -> tuple[list[Episode], list[Episode]]:
    """(fitted, held out) episodes, as the module docstring says.

    Raises:
        AdaptError: fewer than `MIN_EPISODES` episodes.
    """
    if len(episodes) < MIN_EPISODES:
        raise AdaptError(f"adapt needs at least {MIN_EPISODES} labelled episodes (one to "
                         f"fine-tune on, one to stop and calibrate on), got {len(episodes)}")
    order = sorted(episodes, key=lambda e: e.content_hash)
    order = [order[i] for i in np.random.default_rng(cfg.seed).permutation(len(order))]
    n_hold = min(max(1, round(len(order) * cfg.holdout_fraction)), len(order) - 1)
    return order[n_hold:], order[:n_hold]


def selection_folds(fitted: Sequence[Episode], held: Sequence[Episode], cfg: AdaptConfig
                    ) -> list[tuple[list[Episode], list[Episode]]]:
    """Leave-one-episode-out folds over ``fitted + held`` when too few are held out, else ``[]``.

    The held-out episode's own fold comes first; it is the split early stopping would use.
    """
    if len(held) >= cfg.min_selection_episodes:
        return []
    every = list(held) + list(fitted)
    return [([e for j, e in enumerate(every) if j != i], [every[i]]) for i in range(len(every))]


def check_episodes(models: ModelSet, episodes: Sequence[Episode]) -> None:
    """Refuse episodes adapt cannot use, naming the first bad one.

    Raises:
        AdaptError: an episode without a true pose, or with non-finite features.
    """
    for ep in episodes:
        where = ep.source or ep.name
        if ep.pose is None:
            raise AdaptError(f"{where}: no true pose; adapt needs labelled episodes")
        if not np.isfinite(ep.features).all():
            raise AdaptError(f"{where}: non-finite feature values; adapt needs clean episodes")
        if models.feature_set.glance and not np.isfinite(ep.pose[0]).all():
            raise AdaptError(f"{where}: the glance (row 0's pose) is not finite")


def widened_envelope(base: dict[str, Any] | None, episodes: Sequence[Episode]
                     ) -> dict[str, Any]:
    """The base envelope widened to cover the envelope fitted on ``episodes``.

    Ranges and step scales take the wider of the two per feature; the pose prior is the
    row-weighted mixture of the two (mean and covariance of the pooled rows). A base without an
    envelope, or with one this version cannot read, gets the new episodes' own.
    """
    from hapticpose.estimation.envelope import Envelope, EnvelopeError, fit_envelope

    new = fit_envelope(episodes)
    if base is None:
        return new
    try:
        base = Envelope.from_dict(base).to_dict()
    except EnvelopeError:          # an envelope of an older format: the new one replaces it
        return new
    out = copy.deepcopy(base)
    for key, pick in (("low", np.minimum), ("high", np.maximum), ("step", np.maximum),
                      ("action_low", np.minimum), ("action_high", np.maximum)):
        out[key] = pick(np.asarray(base[key], float), np.asarray(new[key], float)).tolist()
    nb, nn = float(base["info"].get("rows", 1)), float(new["info"]["rows"])
    wb, wn = nb / (nb + nn), nn / (nb + nn)
    mb, mn = np.asarray(base["pose_mean"]), np.asarray(new["pose_mean"])
    d = mn - mb
    d[2] = (d[2] + np.pi) % (2 * np.pi) - np.pi
    mean = mb + wn * d
    mean[2] = (mean[2] + np.pi) % (2 * np.pi) - np.pi
    cov = wb * np.asarray(base["pose_cov"]) + wn * np.asarray(new["pose_cov"]) + \
        wb * wn * np.outer(d, d)
    out["pose_mean"], out["pose_cov"] = mean.tolist(), cov.tolist()
    out["pose_step_cov"] = np.maximum(np.asarray(base["pose_step_cov"]),
                                      np.asarray(new["pose_step_cov"])).tolist()
    out["info"] = {**base["info"], "widened_by": {"episodes": new["info"]["episodes"],
                                                  "rows": new["info"]["rows"]}}
    return out


#: The base's data roles that none of its networks was fitted on: the episodes an adapted
#: set's calibration pools with the new held-out ones.
BASE_CALIBRATION_ROLES = ("validation", "test")
#: Test episodes join the base's validation role in the calibration until the base's part holds
#: this many (by content hash; the validation role is never cut): enough for the cross-fit to
#: see how episodes differ, while the calibration's cost, which grows with the rows, stays
#: within `adapt`'s time budget.
BASE_CALIBRATION_EPISODES = 16


def base_calibration_episodes(base: ModelSet, pool: Sequence[Episode] | None = None,
                              limit: int = BASE_CALIBRATION_EPISODES) -> list[Episode]:
    """The base's own episodes of `BASE_CALIBRATION_ROLES`, at most ``limit``.

    From ``pool`` or the paths its manifest names: validation episodes first, then test episodes,
    each in the order of their content hashes.

    Returns ``[]`` when the base records none of those roles or its data cannot be read.
    """
    from hapticpose.data import load_episodes

    recorded = base.manifest.get("data", {}).get("roles", {})
    wanted = {h for r in BASE_CALIBRATION_ROLES for h in recorded.get(r, [])}
    if not wanted:
        return []
    if pool is None:
        paths = [p for p in base.manifest.get("data", {}).get("paths", []) if Path(p).exists()]
        if not paths:
            return []
        pool = load_episodes(paths, skip_bad=True).episodes
    found = [e for e in pool if e.content_hash in wanted and e.pose is not None]
    validation = set(recorded.get("validation", []))
    first = sorted(e.content_hash for e in found if e.content_hash in validation)
    then = sorted(e.content_hash for e in found if e.content_hash not in validation)
    keep = set((first + then)[:limit])
    return [e for e in found if e.content_hash in keep]


def adapt_set(base: ModelSet, episodes: Sequence[Episode], cfg: AdaptConfig | None = None,
              base_episodes: Sequence[Episode] = ()) -> tuple[ModelSet, dict[str, Any]]:
    """Fine-tune a copy of ``base`` on labelled ``episodes`` (``base`` is not modified).

    Args:
        base: the model set to start from.
        episodes: labelled episodes of the new session or object (at least 2).
        cfg: fine-tuning settings.
        base_episodes: the base's episodes that none of its networks was fitted on
            (`base_calibration_episodes`), pooled with the held-out
            new ones for every calibration step; the adapted set lists them as its data
            role ``adapt_calibration``, so that `evaluate` leaves them out.

    Returns:
        ``(adapted, info)``; ``info`` is also stored as the adapted set's
        ``training.adaptation``; ``info["summary"]`` is its short form.

    Raises:
        AdaptError: fewer than 2 episodes, an unlabelled or non-finite one.
    """
    import torch

    cfg = cfg or AdaptConfig()
    check_episodes(base, episodes)
    fitted, held = split_adaptation(episodes, cfg)
    new = {e.content_hash for e in episodes}
    pool = held + [e for e in base_episodes if e.content_hash not in new]
    t0 = time.perf_counter()
    models = copy.deepcopy(base)
    # the stream Γ is not fine-tuned: an adapted set must not serve the base session's one
    models.stream_observation = None
    folds = selection_folds(fitted, held, cfg)
    kw = {"strengths": cfg.strengths, "fit": cfg.fit, "seed": cfg.seed, "folds": folds}
    info: dict[str, Any] = {"fitted": [e.content_hash for e in fitted],
                            "held_out": [e.content_hash for e in held],
                            "selection": (f"leave-one-episode-out over {len(folds)} folds"
                                          if folds else "early stopping on the held-out"),
                            "calibrated_on": {"held_out": len(held),
                                              "base": len(pool) - len(held)},
                            "strengths": list(cfg.strengths), "fit": dataclasses.asdict(cfg.fit),
                            "seed": cfg.seed}
    timings: dict[str, float] = {}
    with torch.random.fork_rng():      # the fine-tuning's seeds leave the caller's RNG alone
        t = time.perf_counter()
        obs = models.observation
        if isinstance(obs, NeuralObservationModel):
            info["observation"] = obs.adapt(fitted, held, **kw)
        elif isinstance(obs, LocalGPObservationModel):
            info["observation"] = obs.adapt(fitted)
        else:
            raise AdaptError(f"adapt: no adaptation for a {type(obs).__name__} Γ")
        timings["observation_s"] = time.perf_counter() - t

        t = time.perf_counter()
        info["critic"] = models.critic.adapt(obs, fitted, held, **kw)
        info["critic_calibration"] = models.critic.calibrate(obs, pool).tolist()
        timings["critic_s"] = time.perf_counter() - t

        t = time.perf_counter()
        if isinstance(models.transition, MLPTransition):
            info["transition"] = models.transition.adapt(fitted, held, **kw)
        else:  # the GP transition keeps its support set: the smoother never uses it
            info["transition"] = {"kept": f"{models.transition.backend} backend not fine-tuned"}
        timings["transition_s"] = time.perf_counter() - t

        t = time.perf_counter()
        prior = models.motion_prior
        if isinstance(prior, OdometryMotionPrior):
            info["motion"] = prior.adapt(fitted, held, **kw)
        elif isinstance(prior, GammaDifferenceMotion):
            info["motion"] = {"follows": "the adapted Γ"}
        prior.calibrate(pool)
        info["motion_calibration"] = prior.calibration.tolist()
        timings["motion_s"] = time.perf_counter() - t

    models.envelope = widened_envelope(base.envelope, episodes)
    if cfg.calibrate:
        from hapticpose.estimation.calibration import CalibrationConfig, fit_calibration

        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            models.calibration = fit_calibration(
                models, pool, cfg=CalibrationConfig(seed=cfg.seed),
                role="adapt: held out + base validation")
        timings["calibration_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    info["timings"] = timings
    info["summary"] = _summary(info, len(fitted), len(held))
    man = copy.deepcopy(base.manifest)
    roles = man.setdefault("data", {}).setdefault("roles", {})
    # the adaptation's episodes count as training data: evaluate excludes them
    roles["adapt"] = [e.content_hash for e in episodes]
    roles["adapt_calibration"] = [e.content_hash for e in pool[len(held):]]
    man["base"] = {"sha256": base.manifest.get("sha256"), "path": None}
    man.setdefault("training", {})["adaptation"] = info
    models.manifest = man
    return models, info


def _summary(info: dict[str, Any], n_fit: int, n_held: int) -> dict[str, Any]:
    """The pull strength each component kept (None: its base weights) and the episode split."""
    def kept(record: dict[str, Any]) -> list[float | None] | float | None | str:
        if "members" in record:
            return [m["strength"] for m in record["members"]]
        return record.get("strength", "n/a")

    return {"fitted_episodes": n_fit, "held_out_episodes": n_held,
            "base_calibration_episodes": info["calibrated_on"]["base"],
            "selection": info["selection"],
            "strength": {k: kept(info[k]) for k in ("observation", "critic", "transition",
                                                     "motion")},
            "wall_s": info["timings"]["total_s"],
            "timings_s": {k: round(v, 2) for k, v in info["timings"].items()}}


@dataclass(frozen=True)
class AdaptCommandConfig:
    """Options of ``hapticpose adapt``.

    Attributes:
        models: the base model set (never modified).
        data: files or directories of labelled episodes of the new session or object.
        out: the adapted set to write (not ``models`` nor inside it).
        episodes_max: use at most this many of the episodes (0: all), picked by a seeded
            order of their content hashes.
        report: labelled episodes to score the base and the adapted set on; episodes also
            given to adapt are left out of the scores.
        features: the feature set the user expects (None: the base's); another is an error.
        estimators: estimators scored in the report.
        seed: orders the episodes, seeds the fine-tuning and the estimators (overrides
            ``tuning.seed``).
        base_data: files or directories holding the base's validation and test episodes
            (found by content hash), when the paths its manifest names cannot be read (the
            set was trained on another machine); empty: those paths.
        progress: progress on stderr.
        tuning: the fine-tuning settings.
    """

    models: str
    data: Sequence[str]
    out: str
    episodes_max: int = 0
    report: Sequence[str] = ()
    features: int | None = None
    estimators: Sequence[str] = ("observation", "smoother")
    seed: int = 0
    progress: bool = True
    tuning: AdaptConfig = field(default_factory=AdaptConfig)
    base_data: Sequence[str] = ()

    def __post_init__(self) -> None:
        from hapticpose.estimation.registry import check_estimator_names

        if self.episodes_max < 0:
            raise AdaptError(f"--episodes-max must be ≥ 0 (0: all), got {self.episodes_max}")
        # The report is scored after the adapted set is saved: a bad name found only then
        # would fail the command with its output already written.
        check_estimator_names(self.estimators, AdaptError, "--estimators: ")


def adapt(cfg: AdaptCommandConfig) -> dict[str, Any]:
    """Load, adapt, save; score before/after on the ``report`` episodes.

    Returns:
        ``{"models", "out", "episodes", "rows", "adapt": summary, "report": {"episodes",
        "rows", "before": {name: metrics}, "after": {...}} or None}``.

    Raises:
        AdaptError: bad ``out``, another feature set, too few / unlabelled episodes, no
            report episode left after removing the adaptation's, or ``base_data`` without
            any of the base's episodes.
    """
    from hapticpose.data import check_output, load_episodes
    from hapticpose.estimation.learned.setfiles import check_target

    src, dst = Path(cfg.models).resolve(), Path(cfg.out).resolve()
    if dst == src or src in dst.parents or dst in src.parents:
        raise AdaptError(f"{cfg.out}: --out must be a new directory, not the input model set "
                         f"{cfg.models}, a folder inside it or one holding it")
    check_output(cfg.out, inputs=list(cfg.data) + list(cfg.report) + list(cfg.base_data),
                 models=[cfg.models], kind="modelset")
    check_target(dst)
    base = ModelSet.load(src)
    if cfg.features is not None and cfg.features != base.feature_set.number:
        raise AdaptError(f"{cfg.models}: the set uses feature set {base.feature_set.number}, "
                         f"not {cfg.features}; adapt keeps a set's features")
    episodes = list(load_episodes(list(cfg.data)).episodes)
    if not episodes:
        raise AdaptError(f"no episodes below {', '.join(cfg.data)}")
    check_episodes(base, episodes)
    if cfg.episodes_max and len(episodes) > cfg.episodes_max:
        order = sorted(episodes, key=lambda e: e.content_hash)
        idx = np.random.default_rng(cfg.seed).permutation(len(order))[:cfg.episodes_max]
        episodes = [order[i] for i in sorted(idx)]
    report_eps: list[Episode] = []
    if cfg.report:
        given = {e.content_hash for e in episodes}
        report_eps = [e for e in load_episodes(list(cfg.report)).episodes
                      if e.pose is not None and e.content_hash not in given]
        if not report_eps:
            raise AdaptError(f"no labelled report episode below {', '.join(cfg.report)} that "
                             f"adapt was not given")
    base_eps = base_calibration_episodes(
        base, load_episodes(list(cfg.base_data), skip_bad=True).episodes if cfg.base_data
        else None)
    if cfg.base_data and not base_eps:
        raise AdaptError(f"{', '.join(cfg.base_data)}: none of {cfg.models}'s validation or "
                         f"test episodes is there (they are matched by content hash)")
    adapted, info = adapt_set(base, episodes, dataclasses.replace(cfg.tuning, seed=cfg.seed),
                              base_eps)
    adapted.manifest["base"]["path"] = str(src)
    adapted.manifest["data"]["adapt_paths"] = [str(Path(p).absolute()) for p in cfg.data]
    adapted.save(dst)
    out: dict[str, Any] = {"models": str(src), "out": str(dst), "episodes": len(episodes),
                           "rows": int(sum(len(e) for e in episodes)),
                           "adapt": info["summary"], "report": None}
    if report_eps:
        out["report"] = {"episodes": len(report_eps),
                         "rows": int(sum(len(e) for e in report_eps)),
                         "before": _scores(base, report_eps, cfg),
                         "after": _scores(ModelSet.load(dst), report_eps, cfg)}
    return out


def _scores(models: ModelSet, episodes: Sequence[Episode], cfg: AdaptCommandConfig
            ) -> dict[str, Any]:
    from hapticpose.estimation.evaluation import score_estimators

    return score_estimators(models, cfg.estimators, episodes, cfg.seed, cfg.progress)


__all__ = ["BASE_CALIBRATION_EPISODES", "BASE_CALIBRATION_ROLES", "MIN_EPISODES",
           "AdaptCommandConfig", "AdaptConfig", "AdaptError", "adapt", "adapt_set",
           "base_calibration_episodes", "check_episodes", "split_adaptation",
           "widened_envelope"]
