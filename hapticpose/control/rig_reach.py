"""``hapticpose reach --config HAND.toml``: one closed-loop reach on the real (or emulated) hand.

The same online estimator, controllers and loop as the simulated `reach` (`runner.run_reach`),
on `HardwareHand`. The goal is given in the hand frame the model set was trained in (mm); for
feature sets 8/9 the glance is the pose at the grasp, measured by the user (``first_pose``).
The real hand knows no true pose, so the outcome is what the belief says: the mean's final
distance to the goal and its 95 % position region. The fingers open whatever ends the reach
(done, step budget, overload, drop, an error, Ctrl-C): `HardwareHand.close` releases them.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hapticpose.control.costs import region95_inside, region95_radius_mm
from hapticpose.control.haptic_servo import servo_signs
from hapticpose.control.modelset_rollout import ModelSetRolloutModel, native_bf16
from hapticpose.control.names import CONTROLLERS
from hapticpose.control.reach import (
    ReachConfig,
    feature_band,
    logged_workspace,
    make_controller,
    resolve_gamma_mode,
    with_load_band,
)
from hapticpose.control.runner import ReachError, ReachOutcome, run_reach
from hapticpose.drivers.base import Hand
from hapticpose.provenance import provenance

#: Controllers that read the true pose every step (a camera): the rig has none.
NEEDS_CAMERA = ("vs", "mpc-vis")


@dataclass(frozen=True)
class RigReachConfig:
    """One reach on the rig.

    Attributes:
        models: model-set directory (trained on this rig's recordings).
        config: the hand's TOML (`hapticpose.drivers.hardware_hand.load_hand_config`).
        controller: one of `CONTROLLERS` except the camera-fed ``vs`` / ``mpc-vis``.
        goal_mm: (x, y) goal in the hand frame, mm.
        first_pose: (x mm, y mm, θ deg) pose at the grasp (the glance), or None; required by
            feature sets 8/9, used as the glance by the others when given.
        estimator: online estimator feeding the controller (``pf`` or ``fixed-lag``).
        samples, horizon: m and H of the MPC variants.
        max_steps: step budget (control periods of the TOML).
        tolerance_mm: the goal radius MPC-cov's 95 % region must fit in.
        goal_epsilon_mm: ε at which OL/HS/MPC/MPC-Critic stop (mean within ε).
        gamma_mode: Γ on the MPC predictions, ``auto``, ``exact``, ``linear`` or ``stream``
            (`reach.resolve_gamma_mode`).
        workspace_data: episodes of this rig (HS signs, OL's initial grasp, MPC-cov's load
            band); empty → the model set's training data when its paths exist.
        seed: seeds the estimator and the controller.
        bf16: bfloat16 rollouts; None: where the CPU has native bf16.
        threads: torch threads for the rollouts.
    """

    models: Path
    config: Path
    controller: str
    goal_mm: tuple[float, float]
    first_pose: tuple[float, float, float] | None = None
    # the loop's settings default as the simulator's `ReachConfig` does
    estimator: str = ReachConfig.estimator
    samples: int = ReachConfig.samples
    horizon: int = ReachConfig.horizon
    max_steps: int = ReachConfig.max_steps
    tolerance_mm: float = ReachConfig.tolerance_mm
    goal_epsilon_mm: float = ReachConfig.goal_epsilon_mm
    gamma_mode: str = ReachConfig.gamma_mode
    workspace_data: tuple[Path, ...] = field(default_factory=tuple)
    seed: int = 0
    bf16: bool | None = None
    threads: int = 1

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ReachError(f"unknown controller {self.controller!r}; valid: "
                             f"{', '.join(c for c in CONTROLLERS if c not in NEEDS_CAMERA)}")
        if self.controller in NEEDS_CAMERA:
            raise ReachError(f"controller {self.controller} reads the true pose every step (a "
                             f"camera); the rig has none: use a haptic controller")
        if len(self.goal_mm) != 2 or not all(math.isfinite(float(v)) for v in self.goal_mm):
            raise ReachError(f"--goal needs two finite numbers X Y (mm), got {self.goal_mm}")
        if self.first_pose is not None and (
                len(self.first_pose) != 3
                or not all(math.isfinite(float(v)) for v in self.first_pose)):
            raise ReachError(f"--first-pose needs three finite numbers X Y THETA (mm, mm, deg), "
                             f"got {self.first_pose}")
        if self.estimator not in ("pf", "fixed-lag"):
            raise ReachError(f"--estimator must be pf or fixed-lag, got {self.estimator!r}")
        for name in ("samples", "horizon", "max_steps", "threads"):
            if getattr(self, name) < 1:
                raise ReachError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def glance(self) -> np.ndarray | None:
        """(3,) the first pose in the estimators' units (mm, mm, rad), or None."""
        if self.first_pose is None:
            return None
        x, y, theta_deg = (float(v) for v in self.first_pose)
        return np.array([x, y, math.radians(theta_deg)])


def open_rig_hand(config: Path) -> Hand:
    """The `HardwareHand` of a TOML (opened; offsets from its session or calibrated)."""
    from hapticpose.drivers.hand_config import load_hand_config
    from hapticpose.drivers.hardware_hand import HardwareHand

    return HardwareHand(load_hand_config(config)).open()


def reach_on_rig(cfg: RigReachConfig, hand: Hand | None = None) -> tuple[dict, ReachOutcome]:
    """Grasp, reach ``cfg.goal_mm`` with ``cfg.controller``, release; the JSON summary.

    Args:
        cfg: the run.
        hand: an open hand to use instead of the TOML's (tests); closed at the end either way.

    Returns:
        ``(summary, outcome)``: the summary of docs/formats.md (``hand: "rig"``), and the reach
        (its ``true_pose`` is empty).
    """
    import torch

    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.registry import make_estimator

    models = ModelSet.load(cfg.models)
    gamma_mode = resolve_gamma_mode(cfg.gamma_mode, models, cfg.models)
    if models.feature_set.glance and cfg.first_pose is None:
        raise ReachError(f"the models use feature set {models.feature_set.number} (with the "
                         f"glance): give the pose at the grasp with --first-pose X Y THETA_DEG")
    episodes = logged_workspace(cfg.workspace_data, models.manifest)
    if cfg.controller == "ol" and not episodes:
        raise ReachError("OL needs the rig's episodes (its mean initial grasp): give --data")
    torch.set_num_threads(cfg.threads)
    bf16 = native_bf16() if cfg.bf16 is None else cfg.bf16
    model = ModelSetRolloutModel(models, bf16=bf16)
    estimator = make_estimator(cfg.estimator, models, seed=cfg.seed)
    goal = np.asarray(cfg.goal_mm, dtype=np.float64)
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        hand = hand if hand is not None else open_rig_hand(cfg.config)
        stack.callback(hand.close)
        initial = np.mean([ep.features[0] for ep in episodes], axis=0) if episodes else None
        ctrl = make_controller(cfg.controller, model, hand, seed=cfg.seed, samples=cfg.samples,
                               horizon=cfg.horizon, goal_epsilon_mm=cfg.goal_epsilon_mm,
                               tolerance_mm=cfg.tolerance_mm, initial_features=initial,
                               max_steps=cfg.max_steps, servo_signs=servo_signs(episodes),
                               gamma_mode=gamma_mode)
        if cfg.controller in ReachConfig.band_controllers and episodes:
            with_load_band(ctrl, feature_band(episodes), ReachConfig.band_weight_mm2)
        outcome = run_reach(hand, ctrl, estimator, goal, max_steps=cfg.max_steps,
                            tolerance_mm=cfg.tolerance_mm, glance=cfg.glance)
    return rig_summary(cfg, outcome, bf16, time.perf_counter() - t0, len(episodes),
                       gamma_mode), outcome


def rig_summary(cfg: RigReachConfig, outcome: ReachOutcome, bf16: bool, wall_s: float,
                workspace_episodes: int, gamma_mode: str) -> dict:
    """The `reach --config` JSON: the belief's outcome and its trajectory (docs/formats.md).

    ``gamma_mode``: the Γ mode the controller ran (``cfg.gamma_mode`` resolved).
    """
    mean, cov = outcome.mean[-1], outcome.cov[-1]
    return {
        "controller": cfg.controller, "hand": "rig", "config": str(cfg.config),
        "goal_mm": [float(v) for v in cfg.goal_mm],
        "first_pose": None if cfg.first_pose is None else [float(v) for v in cfg.first_pose],
        "end": outcome.end, "steps": int(len(outcome.actions)),
        "estimated_goal_error_mm": outcome.estimated_goal_error_mm,
        "region95_radius_mm": region95_radius_mm(cov[:2, :2]),
        "region95_inside_tolerance": bool(region95_inside(mean, cov, outcome.goal_mm,
                                                          cfg.tolerance_mm)),
        "final_mean": [float(v) for v in mean],
        "ms_per_step": outcome.ms_per_step,
        "estimator": cfg.estimator, "samples": cfg.samples, "horizon": cfg.horizon,
        "gamma": gamma_mode, "bf16": bf16, "seed": cfg.seed,
        "workspace_episodes": workspace_episodes, "wall_s": wall_s,
        "trajectory": {"mean": outcome.mean.tolist(), "cov": outcome.cov.tolist(),
                       "actions": outcome.actions.tolist()},
        "provenance": provenance(),
    }
