"""``hapticpose reach``: closed-loop goal reaching in the simulator, as one library call.

`reach(cfg)` loads the model set, builds the online estimator and the controller, samples goals
from the workspace data (see `hapticpose.control.runner`), runs the reaches on `SimHand` and
returns the JSON summary of docs/formats.md (and the per-reach outcomes for plots).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.control.base import Controller
from hapticpose.control.haptic_servo import HapticServo, ServoConfig, servo_signs
from hapticpose.control.modelset_rollout import ModelSetRolloutModel, native_bf16
from hapticpose.control.mpc import GAMMA_MODES, MPCConfig, RandomShootingMPC
from hapticpose.control.mpc_cov import CovarianceAwareMPC, MPCCovConfig
from hapticpose.control.names import CONTROLLERS
from hapticpose.control.open_loop import OpenLoop
from hapticpose.control.rollout import RolloutModel
from hapticpose.control.runner import (
    GoalSampler,
    ReachError,
    ReachOutcome,
    run_reaches,
    summarize_outcomes,
)
from hapticpose.control.visual import VisualMPC, VisualServo
from hapticpose.data.episode import Episode
from hapticpose.drivers.base import Hand
from hapticpose.provenance import provenance


@dataclass(frozen=True)
class ReachConfig:
    """One ``hapticpose reach`` run.

    Attributes:
        models: model-set directory (``hapticpose train --out``).
        object_name: simulated object.
        goals: number of reaches (one fresh grasp each).
        controller: one of `CONTROLLERS`.
        seed: seeds the goals, the hands (seed·1000 + i), the estimator and the controller.
        estimator: online estimator feeding the controller (``pf`` or ``fixed-lag``).
        samples: m for the MPC variants.
        horizon: H for the MPC variants.
        max_steps: step budget per reach (10 Hz steps).
        tolerance_mm: success radius.
        goal_epsilon_mm: ε at which OL/HS/MPC/MPC-Critic/VS/MPC-Vis stop (mean within ε).
        workspace_data: episode paths (store or published) whose visited positions define the
            goal workspace; empty → the model set's training data; if that is unknown, fresh
            random-action episodes are collected in the simulator with a seed of its own.
        workspace_episodes: how many to collect in that last case.
        bf16: run the networks of the MPC rollouts in bfloat16 autocast (state kept float32);
            ``None`` (the default): where the CPU has native bf16 (`native_bf16`), else float32.
        band_controllers: MPC variants whose cost also keeps the predicted actuator loads inside
            the band the workspace data held the object in (`feature_band`; drops and overloads
            happen outside it).
        band_weight_mm2: weight of that penalty (`costs.support_penalty`).
        gamma_mode: Γ on the MPC variants' predicted windows: ``exact`` (the network on all
            m × H), ``linear`` (its expansion about the current window), ``stream`` (the set's
            stateful Γ, `SamplingConfig.gamma_mode`) or ``auto`` (`resolve_gamma_mode`: stream
            where the set has one, else exact).
        region_margin_mm: MPC-cov stops when the 95% region fits in tolerance − this, ...
        stop_mean_mm: ... or when the mean is this close and its expected squared error has not
            improved by ``min_improvement_mm2`` for ``patience`` steps (`MPCCovConfig`; the
            defaults are its own, chosen by `benchmarks/tune_mpc_cov.py`).
        patience: see ``stop_mean_mm``.
        min_improvement_mm2: see ``stop_mean_mm``.
        temperature: MPC-cov's MPPI temperature (`MPCCovConfig.temperature`; the default is
            its own, chosen with the stop constants by `benchmarks/tune_mpc_cov.py`).
        estimator_process: run the estimator in a child process (`EstimatorProcess`), so that
            its update overlaps the controller's rollout (`Controller.prepare`).
        threads: torch threads for the rollouts. More helps only on otherwise idle cores: a busy
            core makes each parallel section wait for a descheduled thread, so the default is 1
            (`benchmarks/mpc.py --threads 2` measures it).
    """

    models: Path
    object_name: str
    goals: int = 50
    controller: str = "mpc-cov"
    seed: int = 0
    estimator: str = "pf"
    samples: int = 1000
    horizon: int = 10
    max_steps: int = 150
    tolerance_mm: float = 4.0
    goal_epsilon_mm: float = 2.0
    workspace_data: tuple[Path, ...] = field(default_factory=tuple)
    workspace_episodes: int = 20
    bf16: bool | None = None
    band_controllers: tuple[str, ...] = ("mpc-cov",)
    band_weight_mm2: float = 1000.0
    gamma_mode: str = "auto"
    region_margin_mm: float = MPCCovConfig.region_margin_mm
    stop_mean_mm: float = MPCCovConfig.stop_mean_mm
    patience: int = MPCCovConfig.patience
    min_improvement_mm2: float = MPCCovConfig.min_improvement_mm2
    temperature: float = MPCCovConfig.temperature
    estimator_process: bool = False
    threads: int = 1

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ReachError(f"unknown controller {self.controller!r}; valid: "
                             f"{', '.join(CONTROLLERS)}")
        if self.goals < 1:
            raise ReachError("--goals must be ≥ 1")
        if self.threads < 1:
            raise ReachError("--threads must be ≥ 1")


#: ``--gamma`` choices of `reach`: ``auto`` and the controllers' own modes.
REACH_GAMMA_MODES = ("auto", *GAMMA_MODES)


def check_stream_gamma(gamma_mode: str, models: Any, path: str) -> None:
    """One-line error when ``--gamma stream`` is asked of a set without a stream Γ."""
    if gamma_mode == "stream" and getattr(models, "stream_observation", None) is None:
        raise ReachError(f"{path}: the model set has no stream Γ (train it with "
                         f"--stream-gamma), so --gamma stream is not available")


def resolve_gamma_mode(gamma_mode: str, models: Any, path: str) -> str:
    """The controllers' Γ mode for ``--gamma``.

    ``auto`` is ``stream`` where the set has a stream Γ (it measured best on goals of other seeds
    than the reported ones: README), else ``exact``; any other mode is checked against the set
    and kept.
    """
    if gamma_mode not in REACH_GAMMA_MODES:
        raise ReachError(f"--gamma must be one of {', '.join(REACH_GAMMA_MODES)}, got "
                         f"{gamma_mode!r}")
    if gamma_mode == "auto":
        return "stream" if getattr(models, "stream_observation", None) is not None else "exact"
    check_stream_gamma(gamma_mode, models, path)
    return gamma_mode


def make_controller(name: str, model: RolloutModel, hand: Hand, *, seed: int = 0,
                    samples: int = 1000, horizon: int = 10, goal_epsilon_mm: float = 2.0,
                    tolerance_mm: float = 4.0, initial_features: np.ndarray | None = None,
                    max_steps: int = 150, servo_signs: tuple[float, float] = (1.0, 1.0),
                    gamma_mode: str = "exact",
                    region_margin_mm: float = MPCCovConfig.region_margin_mm,
                    stop_mean_mm: float = MPCCovConfig.stop_mean_mm,
                    patience: int = MPCCovConfig.patience,
                    min_improvement_mm2: float = MPCCovConfig.min_improvement_mm2,
                    temperature: float = MPCCovConfig.temperature) -> Controller:
    """Build controller ``name`` (one of `CONTROLLERS`) for ``hand``.

    ``servo_signs``: the HS/VS matrix signs for the hand's frame (`haptic_servo.servo_signs`).
    ``gamma_mode``: Γ on the MPC variants' predicted windows, ``exact``, ``linear`` or
    ``stream`` (`SamplingConfig.gamma_mode`). ``region_margin_mm``, ``stop_mean_mm``, ``patience``,
    ``min_improvement_mm2``: MPC-cov's stop constants, ``temperature`` its MPPI temperature
    (`MPCCovConfig`).
    """
    low, high = hand.action_low, hand.action_high
    servo = ServoConfig(goal_epsilon_mm=goal_epsilon_mm, sign_x=servo_signs[0],
                        sign_y=servo_signs[1])
    plain = MPCConfig(samples=samples, horizon=horizon, w1=1.0, w2=0.0,
                      goal_epsilon_mm=goal_epsilon_mm, gamma_mode=gamma_mode, seed=seed)
    critic = MPCConfig(samples=samples, horizon=horizon, w1=0.8, w2=0.2,
                       goal_epsilon_mm=goal_epsilon_mm, gamma_mode=gamma_mode, seed=seed)
    if name == "hs":
        return HapticServo(servo, low, high)
    if name == "vs":
        return VisualServo(hand, servo, low, high)
    if name == "mpc":
        return RandomShootingMPC(model, plain, low, high)
    if name == "mpc-critic":
        return RandomShootingMPC(model, critic, low, high)
    if name == "mpc-vis":
        return VisualMPC(hand, model, plain, low, high)
    if name == "mpc-cov":
        return CovarianceAwareMPC(model, MPCCovConfig(samples=samples, horizon=horizon,
                                                      tolerance_mm=tolerance_mm,
                                                      gamma_mode=gamma_mode,
                                                      region_margin_mm=region_margin_mm,
                                                      stop_mean_mm=stop_mean_mm,
                                                      patience=patience,
                                                      min_improvement_mm2=min_improvement_mm2,
                                                      temperature=temperature, seed=seed),
                                  low, high)
    if name == "ol":
        if initial_features is None:
            raise ReachError("OL needs the mean initial grasp features (workspace episodes)")
        return OpenLoop(RandomShootingMPC(model, critic, low, high), model, initial_features,
                        max_steps=max_steps)
    raise ReachError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")


def with_load_band(ctrl: Controller, band: tuple[np.ndarray, np.ndarray],
                   weight_mm2: float) -> Controller:
    """``ctrl`` with the load-band penalty (`feature_band`) on its planner, if it plans.

    OL's planner is its inner MPC; controllers without a cost (HS, VS) are returned as they are.
    """
    target = ctrl.planner if isinstance(ctrl, OpenLoop) else ctrl
    if hasattr(target, "set_feature_band"):
        target.set_feature_band(band[0], band[1], weight_mm2)
    return ctrl


def _manifest_data_paths(manifest: dict) -> list[Path]:
    """Data paths the model set was trained on (``manifest["data"]["paths"]``), if they exist."""
    paths = (manifest.get("data") or {}).get("paths") or []
    return [Path(v) for v in paths if isinstance(v, str) and Path(v).exists()]


def feature_band(episodes: Sequence[Episode], trim_end_steps: int = 10,
                 quantiles: tuple[float, float] = (0.02, 0.98)) -> tuple[np.ndarray, np.ndarray]:
    """(low (6,), high (6,)): the 2–98% band of the actuator loads in rows with the object held.

    Rows within ``trim_end_steps`` of a drop/overload end are left out; angles and FlX readings
    are unconstrained (±inf).
    """
    rows = []
    for ep in episodes:
        f = ep.features
        if ep.end_reason in ("drop", "load"):
            f = f[:max(len(f) - trim_end_steps, 0)]
        rows.append(f)
    x = np.concatenate(rows) if rows else np.zeros((0, 6))
    low, high = np.full(6, -np.inf), np.full(6, np.inf)
    if len(x):
        low[2:4] = np.quantile(x[:, 2:4], quantiles[0], axis=0)
        high[2:4] = np.quantile(x[:, 2:4], quantiles[1], axis=0)
    return low, high


def logged_workspace(paths: Sequence[Path], manifest: dict, object_name: str | None = None
                     ) -> list[Episode]:
    """The episodes of ``paths``, else of the model set's training data; [] when neither exists.

    With ``object_name``, that object's episodes when there are any.
    """
    from hapticpose.data import load_episodes

    paths = list(paths) or _manifest_data_paths(manifest)
    if not paths:
        return []
    eps = list(load_episodes(paths).episodes)
    return [ep for ep in eps if ep.object == object_name] or eps


def workspace_episodes(cfg: ReachConfig, manifest: dict) -> tuple[list[Episode], str]:
    """Episodes whose visited poses define the goal workspace, and where they came from."""
    eps = logged_workspace(cfg.workspace_data, manifest, cfg.object_name)
    if eps:
        paths = list(cfg.workspace_data) or _manifest_data_paths(manifest)
        return eps, "data: " + ", ".join(str(p) for p in paths)
    from hapticpose.drivers.sim.collect import CollectConfig, iter_episodes

    eps = list(iter_episodes(CollectConfig(object_name=cfg.object_name,
                                           episodes=cfg.workspace_episodes,
                                           seed=10_000 + cfg.seed, progress=False)))
    return eps, f"{cfg.workspace_episodes} fresh random-action sim episodes"


@dataclass(frozen=True)
class ReachParts:
    """What a simulated `reach` run is set up with (also the benchmarks that rerun its goals).

    Attributes:
        models: the loaded `ModelSet`.
        gamma_mode: the controllers' Γ mode (`resolve_gamma_mode` of ``cfg.gamma_mode``).
        bf16: whether the rollout networks run in bfloat16.
        rollout: the set as a `ModelSetRolloutModel`.
        episodes: the goal workspace's episodes (`workspace_episodes`).
        source: where they came from.
        sampler: the goal sampler over them.
        signs: HS/VS servo signs of the hand's frame (`servo_signs`).
        band: (low (6,), high (6,)) the load band (`feature_band`).
    """

    models: Any
    gamma_mode: str
    bf16: bool
    rollout: ModelSetRolloutModel
    episodes: list[Episode]
    source: str
    sampler: GoalSampler
    signs: tuple[float, float]
    band: tuple[np.ndarray, np.ndarray]

    @classmethod
    def of(cls, cfg: ReachConfig, band_quantiles: tuple[float, float] = (0.02, 0.98)
           ) -> ReachParts:
        """Load the set and the workspace of ``cfg`` (``band_quantiles``: `feature_band`'s)."""
        from hapticpose.estimation.models import ModelSet

        models = ModelSet.load(cfg.models)
        gamma_mode = resolve_gamma_mode(cfg.gamma_mode, models, cfg.models)   # before any I/O
        bf16 = native_bf16() if cfg.bf16 is None else cfg.bf16
        rollout = ModelSetRolloutModel(models, bf16=bf16)
        episodes, source = workspace_episodes(cfg, models.manifest)
        return cls(models=models, gamma_mode=gamma_mode, bf16=bf16, rollout=rollout,
                   episodes=episodes, source=source,
                   sampler=GoalSampler.from_episodes(episodes), signs=servo_signs(episodes),
                   band=feature_band(episodes, quantiles=band_quantiles))


def sim_hand(cfg: ReachConfig, i: int) -> Hand:
    """The simulated hand of goal ``i`` of a run (seeded ``cfg.seed`` · 1000 + i)."""
    from hapticpose.drivers.sim import SimHand

    return SimHand(cfg.object_name, seed=cfg.seed * 1000 + i)


def reach(cfg: ReachConfig, progress: bool = True,
          on_interrupt: Callable[[dict], None] | None = None
          ) -> tuple[dict, list[ReachOutcome]]:
    """Run ``cfg.goals`` reaches; returns the JSON summary and the outcomes.

    ``on_interrupt``: called with the summary of the reaches finished so far (``interrupted``:
    true, ``goals`` the number finished, ``goals_asked`` ``cfg.goals``) when the run stops
    early (Ctrl-C, SIGTERM, an error) after at least one reach; the exception then goes on.
    """
    import torch

    from hapticpose.estimation.registry import make_estimator

    torch.set_num_threads(cfg.threads)
    parts = ReachParts.of(cfg)
    models, gamma_mode, bf16, model = parts.models, parts.gamma_mode, parts.bf16, parts.rollout
    episodes, source, sampler, signs, band = (parts.episodes, parts.source, parts.sampler,
                                              parts.signs, parts.band)
    initial = np.mean([ep.features[0] for ep in episodes], axis=0)
    if cfg.estimator_process:
        from hapticpose.control.estimator_process import EstimatorProcess

        estimator = EstimatorProcess(cfg.models, cfg.estimator, seed=cfg.seed)
    else:
        estimator = make_estimator(cfg.estimator, models, seed=cfg.seed)
    use_glance = bool(models.feature_set.glance)

    def make_hand(i: int) -> Hand:
        return sim_hand(cfg, i)

    def make_ctrl(hand: Hand) -> Controller:
        ctrl = make_controller(cfg.controller, model, hand, seed=cfg.seed,
                               samples=cfg.samples, horizon=cfg.horizon,
                               goal_epsilon_mm=cfg.goal_epsilon_mm,
                               tolerance_mm=cfg.tolerance_mm, initial_features=initial,
                               max_steps=cfg.max_steps, servo_signs=signs,
                               gamma_mode=gamma_mode,
                               region_margin_mm=cfg.region_margin_mm,
                               stop_mean_mm=cfg.stop_mean_mm, patience=cfg.patience,
                               min_improvement_mm2=cfg.min_improvement_mm2,
                               temperature=cfg.temperature)
        if cfg.controller in cfg.band_controllers:
            with_load_band(ctrl, band, cfg.band_weight_mm2)
        return ctrl

    t0 = time.perf_counter()
    loads = (band[0][2:4], band[1][2:4])

    def summarize(finished: list[ReachOutcome]) -> dict:
        summary = summarize_outcomes(cfg.controller, finished,
                                     load_band=loads if np.isfinite(loads).all() else None)
        summary.update({"object": cfg.object_name, "estimator": cfg.estimator,
                        "samples": cfg.samples, "horizon": cfg.horizon, "seed": cfg.seed,
                        "gamma": gamma_mode, "bf16": bf16,
                        "estimator_process": cfg.estimator_process,
                        "threads": cfg.threads,
                        "goal_workspace": {"source": source, **sampler.info},
                        "servo_signs": list(signs),
                        "load_band": ([loads[0].tolist(), loads[1].tolist()]
                                      if cfg.controller in cfg.band_controllers else None),
                        "wall_s": time.perf_counter() - t0, "provenance": provenance()})
        return summary

    outcomes: list[ReachOutcome] = []
    try:
        with contextlib.ExitStack() as stack:
            if cfg.estimator_process:
                stack.callback(estimator.close)
            advance = None
            if progress:
                from rich.progress import Progress

                bar = stack.enter_context(Progress(transient=True, console=_stderr()))
                task = bar.add_task(f"reach {cfg.controller} {cfg.object_name}",
                                    total=cfg.goals)
                advance = lambda _i: bar.advance(task)  # noqa: E731
            run_reaches(make_hand, make_ctrl, estimator, sampler, cfg.goals,
                        seed=cfg.seed, max_steps=cfg.max_steps, use_glance=use_glance,
                        tolerance_mm=cfg.tolerance_mm, progress=advance, outcomes=outcomes)
    except BaseException:   # Ctrl-C, SIGTERM (the CLI's `Terminated`), or a failure
        if on_interrupt is not None and outcomes:
            on_interrupt(summarize(outcomes) | {"interrupted": True, "goals_asked": cfg.goals})
        raise
    return summarize(outcomes), outcomes


def _stderr():  # noqa: ANN202
    from rich.console import Console

    return Console(stderr=True)


def reach_many(configs: Sequence[ReachConfig]) -> list[dict]:
    """Run several configs (the Table III benchmark)."""
    return [reach(c)[0] for c in configs]
