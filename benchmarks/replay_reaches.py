"""Replay chosen goals of a `hapticpose reach` run with one MPC-cov setting changed.

The goals and hands are those of ``reach --seed S`` (goal i: hand seed S·1000 + i, the goal
drawn from the same goal sampler stream), so a miss can be run again with another temperature,
horizon, perturbation, load band or step budget to see what it takes. ``--misses F`` replays
the goals a ``reach --json F`` run did not reach. Prints one line per reach and the tally.

    python benchmarks/replay_reaches.py --models DIR --object cyl30 --seed 5 --misses reach.json \
        [--temperature 0.5] [--horizon 20] [--noise-fraction 0.5] [--band-quantile 0.01] \
        [--max-steps 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np


def goal_indices(args: argparse.Namespace) -> list[int]:
    """The goals to replay: ``--goals-index`` or the misses of ``--misses``."""
    if args.misses is not None:
        doc = json.loads(args.misses.read_text())
        return [i for i, r in enumerate(doc["reaches"]) if not r["success"]]
    return sorted({int(i) for i in args.goals_index.split(",")})


def main(argv: list[str] | None = None) -> int:
    """Replay the goals and print their outcomes."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--object", default="cyl30")
    p.add_argument("--seed", type=int, default=5, help="the reach run's seed")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--goals-index", help="comma-separated goal indices of the run")
    which.add_argument("--misses", type=Path, help="a reach --json file: replay its misses")
    p.add_argument("--temperature", type=float, default=None)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--noise-fraction", type=float, default=None)
    p.add_argument("--band-quantile", type=float, default=0.02,
                   help="the load band's lower quantile (the upper is 1 − it; reach: 0.02)")
    p.add_argument("--max-steps", type=int, default=150)
    args = p.parse_args(argv)

    import torch

    from hapticpose.control import reach as reach_mod
    from hapticpose.control.modelset_rollout import ModelSetRolloutModel, native_bf16
    from hapticpose.control.runner import GoalSampler, run_reach
    from hapticpose.drivers.sim import SimHand
    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.registry import make_estimator

    torch.set_num_threads(1)
    cfg = reach_mod.ReachConfig(models=args.models, object_name=args.object, seed=args.seed,
                                max_steps=args.max_steps)
    models = ModelSet.load(args.models)
    gamma = reach_mod.resolve_gamma_mode(cfg.gamma_mode, models, str(args.models))
    model = ModelSetRolloutModel(models, bf16=native_bf16())
    episodes, _ = reach_mod.workspace_episodes(cfg, models.manifest)
    sampler = GoalSampler.from_episodes(episodes)
    band = reach_mod.feature_band(episodes, quantiles=(args.band_quantile,
                                                       1.0 - args.band_quantile))
    estimator = make_estimator(cfg.estimator, models, seed=args.seed)
    changes = {k: v for k, v in (("temperature", args.temperature), ("horizon", args.horizon),
                                 ("noise_fraction", args.noise_fraction)) if v is not None}
    wanted = goal_indices(args)
    rng = np.random.default_rng(args.seed)
    outcomes = []
    for i in range(max(wanted, default=-1) + 1):
        hand = SimHand(args.object, seed=args.seed * 1000 + i)
        try:
            first = hand.grasp()
            goal = sampler.sample(np.asarray(hand.true_pose()), rng)   # keeps the goal stream
            if i not in wanted:
                continue
            ctrl = reach_mod.make_controller("mpc-cov", model, hand, seed=args.seed,
                                             horizon=args.horizon or cfg.horizon,
                                             gamma_mode=gamma,
                                             servo_signs=reach_mod.servo_signs(episodes),
                                             **({"temperature": args.temperature}
                                                if args.temperature is not None else {}))
            if args.noise_fraction is not None:
                ctrl.cfg = dataclasses.replace(ctrl.cfg, noise_fraction=args.noise_fraction)
            ctrl.set_feature_band(band[0], band[1], cfg.band_weight_mm2)
            o = run_reach(hand, ctrl, estimator, goal, max_steps=args.max_steps,
                          use_glance=bool(models.feature_set.glance), first_sample=first)
            outcomes.append(o)
            print(f"goal {i}: {o.end} after {len(o.true_pose) - 1} steps, true error "
                  f"{o.start_error_mm:.2f} → {o.goal_error_mm:.2f} mm "
                  f"({'reached' if o.success else 'missed'})", flush=True)
        finally:
            hand.close()
    ends = {}
    for o in outcomes:
        ends[o.end] = ends.get(o.end, 0) + 1
    print(f"replayed {len(outcomes)} goals of seed {args.seed} with {changes or 'no change'}, "
          f"band quantile {args.band_quantile:g}, ≤ {args.max_steps} steps: "
          f"{sum(o.success for o in outcomes)} reached, {sum(o.dropped for o in outcomes)} "
          f"drops, ends {ends}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
