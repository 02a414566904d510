"""`train(cfg)`: fit Γ, the critic, the transition model and the motion prior; save a ModelSet.

Split (episode-wise, `hapticpose.data.split_episodes` with the run's seed; default shares
55 / 10 / 15 / 20 %, `hapticpose.data.splits.DEFAULT_FRACTIONS`):
    train       Γ, transition model, motion prior
    critic      the critic (episodes Γ never saw, so its residuals are honest)
    validation  early stopping of Γ / transition / motion, calibration of the critic, the motion
                prior and every estimator's fusion parameters
    test        untouched (what `evaluate` reports on)
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data import (
    ROLES,
    SplitConfig,
    check_output,
    feature_set,
    load_episodes,
    skipped_files,
    split_episodes,
)
from hapticpose.data.episode import Episode
from hapticpose.errors import HapticposeError
from hapticpose.estimation.calibration_scale import CROSSFIT_POOLING
from hapticpose.estimation.critic.nll import NLLCritic, residuals
from hapticpose.estimation.envelope import fit_envelope
from hapticpose.estimation.metrics import CHI2_95_3DOF
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.motion import GammaDifferenceMotion, OdometryMotionPrior, motion_errors
from hapticpose.estimation.observation import BACKENDS as OBSERVATION_BACKENDS
from hapticpose.estimation.observation.neural import ANGLE_COLUMNS
from hapticpose.estimation.transition import BACKENDS as TRANSITION_BACKENDS


class TrainingError(HapticposeError):
    """Training cannot start (no data, no poses, unknown backend...)."""


@dataclass
class TrainConfig:
    """Options of ``hapticpose train``.

    Attributes:
        data: files or directories of episodes.
        out: model set directory to write.
        object: keep only this object (``None``: every object found).
        features: feature combination 1–9.
        observation: ``gp``, ``mlp`` or ``lstm``.
        transition: transition backend.
        seed: seeds the split and every initialisation.
        window: observation window w.
        history: transition history k.
        split_by: ``episode`` or ``plan``.
        split_fractions: shares of the train, critic, validation and test roles (summing to
            1); ``None``: `hapticpose.data.splits.DEFAULT_FRACTIONS`.
        epochs: cap the maximum epochs of every network (0: each backend's default).
        motion_forms: which motion-prior forms to measure; the better (10-step position RMSE on
            validation) is kept.
        members: networks averaged in Γ (0: the backend's default; ignored by the GP).
        threads: torch threads for training (0: leave torch's default).
        relative_angles: Γ takes the actuator angles relative to the episode's first row
            (q − q_0 + training mean of q_0; MLP / LSTM only): removes the angle baseline that
            drifts between recording sessions (the README gives the measured gain). ``None``:
            on for the MLP and LSTM, off for the local GP. Prediction then needs the episode's
            first feature row (``start``; the estimators and controllers keep it). The
            Γ-difference motion form is not measured with it (odometry is kept).
        calibrate: fit the estimators' fusion parameters on the validation role and store them
            with the set (`hapticpose.estimation.calibration`).
        crossfit_pooling: how that calibration's cross-fit pools its held-out episodes
            (`CalibrationConfig.crossfit_pooling`).
        stream_gamma: also fit the stateful Γ (`observation.stream`) on the train role,
            early-stopped on the validation role: the controllers' Γ by default (``reach
            --gamma auto``); the estimators do not use it.
        progress: progress bars on stderr.
        skip_bad: go on without bad input files (listed in the report's ``skipped``); by
            default a bad file is an error.
    """

    data: list[str] = field(default_factory=list)
    out: str = ""
    object: str | None = None
    features: int = 7
    observation: str = "lstm"
    transition: str = "mlp"
    seed: int = 0
    window: int = 5
    history: int = 2
    split_by: str = "episode"
    split_fractions: tuple[float, float, float, float] | None = None
    epochs: int = 0
    motion_forms: tuple[str, ...] = ("odometry", "gamma-difference")
    members: int = 0
    threads: int = 0
    relative_angles: bool | None = None
    calibrate: bool = True
    crossfit_pooling: str = CROSSFIT_POOLING
    stream_gamma: bool = True
    progress: bool = True
    skip_bad: bool = False


def split_config(cfg: TrainConfig) -> SplitConfig:
    """The `SplitConfig` of a training run (one-line `TrainingError` on bad fractions)."""
    if cfg.split_fractions is None:
        return SplitConfig(by=cfg.split_by, seed=cfg.seed)
    shares = tuple(cfg.split_fractions)
    if len(shares) != len(ROLES):
        raise TrainingError(f"split_fractions must be {len(ROLES)} numbers ({', '.join(ROLES)}), "
                            f"got {cfg.split_fractions!r}")
    try:
        return SplitConfig(by=cfg.split_by, seed=cfg.seed,
                           fractions=dict(zip(ROLES, shares, strict=True)))
    except ValueError as exc:
        raise TrainingError(f"split_fractions: {exc}") from None


def load_training_episodes(paths: Sequence[str], object_name: str | None, *,
                           skip_bad: bool = False, skipped: list | None = None
                           ) -> list[Episode]:
    """Unique episodes with a true pose below ``paths`` (optionally one object).

    Args:
        paths: episode files or folders, read with `load_episodes`.
        object_name: keep only this object's episodes (None: every object).
        skip_bad: go on without bad files, appending their `DatasetError` to ``skipped``.
        skipped: a list the bad files' errors are appended to, or None.
    """
    result = load_episodes(list(paths), objects=[object_name] if object_name else None,
                           skip_bad=skip_bad)
    if skipped is not None:
        skipped.extend(result.errors)
    eps = [ep for ep in result.episodes if ep.pose is not None]
    if not eps:
        what = f" of object {object_name!r}" if object_name else ""
        raise TrainingError(f"no episodes{what} with a true pose below {', '.join(paths)}")
    return eps


def observation_metrics(models: ModelSet, episodes: Sequence[Episode]) -> dict[str, float]:
    """Observation-only accuracy and consistency over ``episodes`` (rows pooled)."""
    from hapticpose.estimation.metrics import summarize_errors

    zs, rs, ts = [], [], []
    for ep in episodes:
        z, r = models.measure(ep.features, ep.pose[0] if models.feature_set.glance else None)
        zs.append(z)
        rs.append(r)
        ts.append(ep.pose)
    return summarize_errors(np.concatenate(zs), np.concatenate(rs), np.concatenate(ts))


def train(cfg: TrainConfig, episodes: Sequence[Episode] | None = None
          ) -> tuple[ModelSet, dict[str, Any]]:
    """Train every model, save the set to ``cfg.out`` and return it with a report.

    Args:
        cfg: options.
        episodes: already loaded episodes (skips loading ``cfg.data``; used by benchmarks).

    Returns:
        ``(models, report)``; the report is also stored in the manifest.
    """
    import torch

    if cfg.observation not in OBSERVATION_BACKENDS:
        raise TrainingError(f"unknown observation backend {cfg.observation!r}; valid: "
                            f"{', '.join(OBSERVATION_BACKENDS)}")
    if cfg.transition not in TRANSITION_BACKENDS:
        raise TrainingError(f"unknown transition backend {cfg.transition!r}; valid: "
                            f"{', '.join(TRANSITION_BACKENDS)}")
    if cfg.members < 0:
        raise TrainingError(f"members must be ≥ 0 (0: the backend's default), got {cfg.members}")
    if cfg.epochs < 0:
        raise TrainingError(f"epochs must be ≥ 0 (0: each backend's default), got {cfg.epochs}")
    if cfg.calibrate:   # a bad calibration option is found now, not after training
        from hapticpose.estimation.calibration import CalibrationConfig

        calibration_cfg = CalibrationConfig(seed=cfg.seed, crossfit_pooling=cfg.crossfit_pooling)
    if cfg.out:  # before any work: a bad --out is found now, not after training
        check_output(cfg.out, kind="modelset", inputs=cfg.data)
    try:
        fs = feature_set(cfg.features)
    except KeyError as exc:
        raise TrainingError(str(exc.args[0])) from None
    if cfg.out:   # refused before the work, not after it (a file, or a folder not a model set)
        from hapticpose.estimation.learned.setfiles import check_target

        check_target(Path(cfg.out))
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    bad: list = []
    eps = list(episodes) if episodes is not None else load_training_episodes(
        cfg.data, cfg.object, skip_bad=cfg.skip_bad, skipped=bad)
    if cfg.object:
        eps = [ep for ep in eps if ep.object == cfg.object]
    # a non-finite feature row loads (the estimators gate it) but would poison a network's loss
    nonfinite = sum(1 for ep in eps if not np.isfinite(ep.features).all())
    eps = [ep for ep in eps if np.isfinite(ep.features).all()]
    split = split_config(cfg)
    roles = split_episodes(eps, split)
    for role in ("train", "critic", "validation"):
        if not roles[role]:
            raise TrainingError(f"too few episodes ({len(eps)}) for a {role} role")
    timings: dict[str, float] = {}

    t = time.perf_counter()
    kwargs = {"members": cfg.members} if cfg.members and cfg.observation != "gp" else {}
    relative = cfg.relative_angles if cfg.relative_angles is not None else \
        cfg.observation != "gp"
    cfg = dataclasses.replace(cfg, relative_angles=relative)     # the report says which
    if relative:
        if cfg.observation == "gp":
            raise TrainingError("relative angles are an option of the mlp and lstm observation "
                                "models, not of the local GP")
        kwargs["start_relative"] = ANGLE_COLUMNS
    obs = OBSERVATION_BACKENDS[cfg.observation](fs, cfg.window, **kwargs)
    _cap_epochs(obs, cfg.epochs)
    obs.fit(roles["train"], seed=cfg.seed, validation=roles["validation"],
            progress=cfg.progress)
    timings["observation_s"] = time.perf_counter() - t

    t = time.perf_counter()
    critic = NLLCritic(fs, cfg.window)
    _cap_epochs(critic, cfg.epochs)
    critic = critic.fit(obs, roles["critic"], seed=cfg.seed,
                                           progress=cfg.progress)
    calibration = critic.calibrate(obs, roles["validation"])
    timings["critic_s"] = time.perf_counter() - t

    t = time.perf_counter()
    transition = TRANSITION_BACKENDS[cfg.transition](cfg.history)
    _cap_epochs(transition, cfg.epochs)
    transition.fit(roles["train"], seed=cfg.seed, validation=roles["validation"],
                   progress=cfg.progress)
    timings["transition_s"] = time.perf_counter() - t

    t = time.perf_counter()
    candidates = {}
    if "odometry" in cfg.motion_forms:
        odo = OdometryMotionPrior(fs, cfg.history)
        _cap_epochs(odo, cfg.epochs)
        odo.fit(roles["train"], seed=cfg.seed, validation=roles["validation"],
                progress=cfg.progress)
        odo.calibrate(roles["validation"])
        candidates["odometry"] = odo
    # Γ-difference rows carry no episode start, which a start-relative Γ needs.
    if "gamma-difference" in cfg.motion_forms and not obs.needs_start:
        gd = GammaDifferenceMotion(obs)
        gd.fit_variance(roles["train"][:20])
        gd.calibrate(roles["validation"])
        candidates["gamma-difference"] = gd
    motion_report = {name: motion_errors(p, roles["validation"]) for name, p in
                     candidates.items()}
    best = min(candidates, key=lambda n: motion_report[n].get("10", motion_report[n]["1"])
               ["position_rmse_mm"])
    timings["motion_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start

    models = ModelSet(fs, cfg.window, cfg.history, obs, critic, transition, candidates[best],
                      envelope=fit_envelope(roles["train"]))
    stream_report = None
    if cfg.stream_gamma:
        t = time.perf_counter()
        stream_report = fit_stream_gamma(models, roles["train"], roles["validation"],
                                         seed=cfg.seed, epochs=cfg.epochs,
                                         progress=cfg.progress)
        timings["stream_observation_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t_start
    spread_summary = lookahead = theta_floor = start_prior = None
    if cfg.calibrate:
        from hapticpose.estimation.calibration import (
            POPULATION_ROLES,
            fit_calibration,
            lookahead_summary,
            start_prior_summary,
            start_spread_summary,
            theta_floor_summary,
        )

        t = time.perf_counter()
        models.calibration = fit_calibration(
            models, roles["validation"], cfg=calibration_cfg,
            progress=cfg.progress,
            population=[ep for r in POPULATION_ROLES for ep in roles[r]])
        timings["calibration_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t_start
        spread_summary = start_spread_summary(models.calibration)
        lookahead = lookahead_summary(models.calibration)
        theta_floor = theta_floor_summary(models.calibration)
        start_prior = start_prior_summary(models.calibration)
    val_metrics = observation_metrics(models, roles["validation"])
    report = {
        "config": {k: (list(v) if isinstance(v, tuple) else v)
                   for k, v in dataclasses.asdict(cfg).items()},
        "split": {"by": cfg.split_by, "seed": cfg.seed,
                  "fractions": split.fractions,
                  "episodes": {r: len(v) for r, v in roles.items()},
                  "rows": {r: int(sum(len(e) for e in v)) for r, v in roles.items()},
                  "excluded_nonfinite_features": nonfinite},
        "timings": timings,
        "critic_calibration": calibration.tolist(),
        "validation_observation": val_metrics,
        "motion": {"kept": best, "validation": motion_report},
        "observation_info": obs.info, "critic_info": critic.info,
        "transition_info": transition.info,
        "validation_stream_observation": stream_report,
        "start_spread": spread_summary,
        "smoother_lookahead": lookahead,
        "theta_floor": theta_floor,
        "start_prior": start_prior,
        "skipped": skipped_files(bad),
    }
    models.manifest = {
        "data": {"paths": [str(Path(p).absolute()) for p in cfg.data],
                 "objects": sorted({ep.object for ep in eps}),
                 "roles": {r: [ep.content_hash for ep in v] for r, v in roles.items()}},
        "training": report,
    }
    if cfg.out:
        models.save(cfg.out)
    return models, report


def stream_metrics(stream: Any, episodes: Sequence[Episode]) -> dict[str, float]:
    """Position RMSE (mm) and orientation RMSE (deg) of the stream Γ over whole episodes."""
    from hapticpose.estimation.metrics import orientation_rmse_deg, position_rmse_mm

    pred = np.concatenate([stream.predict(ep.features,
                                          ep.pose[0] if stream.feature_set.glance else None)
                           for ep in episodes])
    truth = np.concatenate([ep.pose for ep in episodes])
    return {"position_rmse_mm": position_rmse_mm(pred, truth),
            "orientation_rmse_deg": orientation_rmse_deg(pred, truth)}


def fit_stream_gamma(models: ModelSet, train_episodes: Sequence[Episode],
                     validation: Sequence[Episode], *, seed: int = 0, epochs: int = 0,
                     progress: bool = False) -> dict[str, float]:
    """Fit the set's stream Γ as ``train`` does and store it in ``models``.

    Its inputs take the actuator angles relative to the episode's start where the window Γ's
    do; ``validation`` early-stops it; ``epochs`` caps its epochs (0: its default).

    Returns:
        `stream_metrics` on ``validation``.
    """
    from hapticpose.estimation.observation.stream import StreamObservationModel

    stream = StreamObservationModel(models.feature_set, start_relative=ANGLE_COLUMNS
                                    if models.observation.needs_start else ())
    _cap_epochs(stream, epochs)
    stream.fit(train_episodes, seed=seed, validation=validation, progress=progress)
    models.stream_observation = stream
    return stream_metrics(stream, validation)


def _cap_epochs(model: Any, epochs: int) -> None:
    fit = getattr(model, "fit_config", None)
    if epochs and fit is not None:
        fit.epochs = min(fit.epochs, epochs)


def coverage_of(err: np.ndarray, sigma: np.ndarray) -> float:
    """Fraction of rows with diagonal-Gaussian NEES below the 95% χ² (3 dof) bound."""
    return float(np.mean(np.sum((err / sigma) ** 2, axis=1) <= CHI2_95_3DOF))


__all__ = ["TrainConfig", "TrainingError", "load_training_episodes", "observation_metrics",
           "residuals", "train"]
