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
    from hapticpose.control.runner import run_reaches
    from hapticpose.estimation.registry import make_estimator

    torch.set_num_threads(1)
    wanted = goal_indices(args)
    cfg = reach_mod.ReachConfig(models=args.models, object_name=args.object, seed=args.seed,
                                max_steps=args.max_steps)
    parts = reach_mod.ReachParts.of(cfg, band_quantiles=(args.band_quantile,
                                                         1.0 - args.band_quantile))
    estimator = make_estimator(cfg.estimator, parts.models, seed=args.seed)
    changes = {k: v for k, v in (("temperature", args.temperature), ("horizon", args.horizon),
                                 ("noise_fraction", args.noise_fraction)) if v is not None}

    def make_ctrl(hand):  # noqa: ANN001, ANN202
        ctrl = reach_mod.make_controller("mpc-cov", parts.rollout, hand, seed=args.seed,
                                         horizon=args.horizon or cfg.horizon,
                                         gamma_mode=parts.gamma_mode, servo_signs=parts.signs,
                                         **({"temperature": args.temperature}
                                            if args.temperature is not None else {}))
        if args.noise_fraction is not None:
            ctrl.cfg = dataclasses.replace(ctrl.cfg, noise_fraction=args.noise_fraction)
        ctrl.set_feature_band(parts.band[0], parts.band[1], cfg.band_weight_mm2)
        return ctrl

    outcomes = run_reaches(lambda i: reach_mod.sim_hand(cfg, i), make_ctrl, estimator,
                           parts.sampler, max(wanted, default=-1) + 1, seed=args.seed,
                           max_steps=args.max_steps,
                           use_glance=bool(parts.models.feature_set.glance), only=set(wanted))
    for i, o in zip(wanted, outcomes, strict=True):
        print(f"goal {i}: {o.end} after {len(o.true_pose) - 1} steps, true error "
              f"{o.start_error_mm:.2f} → {o.goal_error_mm:.2f} mm "
              f"({'reached' if o.success else 'missed'})")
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
