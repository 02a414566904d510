"""``hapticpose reach``: closed-loop goal reaching in the simulator (contract in docs/cli.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hapticpose._cli.common import (
    COUNT1,
    FINITE,
    SEED,
    CliError,
    stdout_console,
    write_json,
)
from hapticpose._cli.live import add_rerun_args, log_reaches, open_view


def register(sub) -> None:  # noqa: ANN001
    """Add the ``reach`` command."""
    from hapticpose.control.names import CONTROLLERS

    p = sub.add_parser("reach", help="closed-loop goal reaching in the simulator, or on the "
                                     "real hand with --config")
    p.add_argument("--models", required=True, type=Path, help="model-set directory")
    p.add_argument("--object", default=None, help="simulated object (e.g. cyl30)")
    p.add_argument("--goals", type=COUNT1, default=50, help="number of random goals (simulator)")
    rig = p.add_argument_group("on the real hand (docs/hardware.md)")
    rig.add_argument("--config", type=Path, default=None, metavar="HAND.toml",
                     help="run one reach on the hand this TOML describes instead of the "
                          "simulator")
    rig.add_argument("--goal", type=FINITE, nargs=2, default=None, metavar=("X", "Y"),
                     help="with --config: the goal in the hand frame, mm")
    rig.add_argument("--first-pose", type=FINITE, nargs=3, default=None,
                     metavar=("X", "Y", "THETA_DEG"),
                     help="with --config: the object's pose at the grasp (mm, mm, deg), the "
                          "glance; needed by feature sets 8/9")
    p.add_argument("--controller", required=True, choices=CONTROLLERS)
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--json", default=None, help="write the summary JSON here ('-' = stdout)")
    p.add_argument("--plots", type=Path, default=None, help="directory for per-reach plots")
    p.add_argument("--estimator", default="pf", choices=("pf", "fixed-lag"),
                   help="online estimator feeding the controller")
    p.add_argument("--samples", type=COUNT1, default=1000, help="MPC sample count m")
    p.add_argument("--horizon", type=COUNT1, default=10, help="MPC horizon H")
    p.add_argument("--max-steps", type=COUNT1, default=150, help="step budget per reach")
    p.add_argument("--fp32", action="store_true",
                   help="run rollout networks in float32 (default: bfloat16 autocast where the "
                        "CPU has native bf16, else float32)")
    p.add_argument("--gamma", default="auto", choices=("auto", "exact", "linear", "stream"),
                   help="Γ on the MPC predictions: the network on every predicted window, "
                        "its first-order expansion about the current one (faster), or the "
                        "set's stateful Γ carried along the reach (train --stream-gamma); "
                        "auto (default): stream where the set has one, else exact")
    p.add_argument("--data", nargs="*", type=Path, default=(),
                   help="episodes defining the goal workspace (default: the training data)")
    p.add_argument("--estimator-process", action="store_true",
                   help="run the estimator in a child process, overlapping its update with the "
                        "MPC rollout (uses a second core)")
    p.add_argument("--threads", type=COUNT1, default=1,
                   help="torch threads for the MPC rollouts (2 uses both cores of a 2-core CPU)")
    add_rerun_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Parse → `ReachConfig` → `reach` (or `RigReachConfig` → `reach_on_rig` with --config)."""
    from hapticpose.control.reach import ReachConfig, reach
    from hapticpose.data import check_outputs

    check_outputs([("--json", args.json, "file"), ("--plots", args.plots, "dir")],
                  inputs=list(args.data), models=[args.models])
    if args.config is not None:
        return run_on_rig(args)
    if args.object is None:
        raise CliError("reach needs --object (the simulator) or --config HAND.toml (the hand)")
    if args.goal is not None or args.first_pose is not None:
        raise CliError("--goal and --first-pose are for the real hand: give --config HAND.toml")
    cfg = ReachConfig(models=args.models, object_name=args.object, goals=args.goals,
                      controller=args.controller, seed=args.seed, estimator=args.estimator,
                      samples=args.samples, horizon=args.horizon, max_steps=args.max_steps,
                      workspace_data=tuple(args.data), bf16=False if args.fp32 else None,
                      gamma_mode=args.gamma, estimator_process=args.estimator_process,
                      threads=args.threads)
    view = open_view(args, "reach")

    def keep_finished(partial: dict) -> None:
        # a run stopped by Ctrl-C, a signal or a failure keeps the reaches it finished
        write_json(partial, args.json)
        print(f"hapticpose: the run stopped after {partial['goals']} of "
              f"{partial['goals_asked']} reaches; their report: {args.json}", file=sys.stderr)

    summary, outcomes = reach(cfg, on_interrupt=keep_finished if args.json not in (None, "-")
                              else None)
    if args.json is not None:  # the small report before the plots: an interrupted run keeps it
        write_json(summary, args.json)
    if view is not None:
        with view:
            log_reaches(view, args.controller, outcomes)
    if args.plots is not None:
        from hapticpose.control.plots import plot_reaches

        plot_reaches(outcomes, args.plots, f"{args.object}_{args.controller}")
    if args.json != "-":
        con = stdout_console()
        con.print(f"{summary['controller']} on {args.object}: {summary['goals']} goals, "
                  f"success {100 * summary['success_rate']:.0f}%, goal error "
                  f"{summary['goal_error_mm']['mean']:.1f} ± {summary['goal_error_mm']['std']:.1f}"
                  f" mm, path {summary['path_length_mm']['mean']:.1f} ± "
                  f"{summary['path_length_mm']['std']:.1f} mm, "
                  f"{summary['ms_per_step']:.1f} ms/step, drops {summary['drops']}")
        budget, at_band = summary["ends"].get("budget", 0), summary.get("budget_at_load_band", 0)
        if at_band:
            con.print(f"{at_band} of the {budget} reaches that ran out of steps spent most of "
                      f"them with a load at the load band's edge (pushing along it, where the "
                      f"object moves slowly; load_band_share in --json)", highlight=False,
                      soft_wrap=True)
    return 0


def run_on_rig(args: argparse.Namespace) -> int:
    """``reach --config``: one reach on the real hand; the summary on stdout or in --json."""
    from hapticpose.control.rig_reach import RigReachConfig, reach_on_rig

    if args.goal is None:
        raise CliError("reach --config needs --goal X Y (mm, in the hand frame)")
    if args.object is not None or args.plots is not None or args.rerun or args.rerun_save \
            or args.estimator_process:
        raise CliError("--object, --plots, --rerun and --estimator-process are for the "
                       "simulator, not --config")
    cfg = RigReachConfig(models=args.models, config=args.config, controller=args.controller,
                         goal_mm=tuple(args.goal),
                         first_pose=None if args.first_pose is None else tuple(args.first_pose),
                         estimator=args.estimator, samples=args.samples, horizon=args.horizon,
                         max_steps=args.max_steps, gamma_mode=args.gamma,
                         workspace_data=tuple(args.data), seed=args.seed,
                         bf16=False if args.fp32 else None, threads=args.threads)
    summary, _ = reach_on_rig(cfg)
    if args.json is not None:
        write_json(summary, args.json)
    if args.json != "-":
        stdout_console().print(
            f"{summary['controller']} on the hand: ended {summary['end']} after "
            f"{summary['steps']} steps; the estimate is {summary['estimated_goal_error_mm']:.1f} "
            f"mm from the goal, 95% region radius {summary['region95_radius_mm']:.1f} mm, "
            f"{summary['ms_per_step']:.1f} ms/step", highlight=False)
    return 0


def print_reach_table(summaries: list[dict]) -> None:
    """Print `reach` summaries (docs/formats.md JSON), one row per controller."""
    from rich.table import Table

    t = Table(title="goal reaching in the simulator (success: true final position within 4 mm)")
    for col in ("controller", "goals", "success", "goal error mm", "path mm", "drops",
                "ms/step"):
        t.add_column(col, justify="left" if col == "controller" else "right")
    for s in summaries:
        t.add_row(s["controller"], str(s["goals"]), f"{100 * s['success_rate']:.0f}%",
                  f"{s['goal_error_mm']['mean']:.1f} ± {s['goal_error_mm']['std']:.1f}",
                  f"{s['path_length_mm']['mean']:.1f} ± {s['path_length_mm']['std']:.1f}",
                  str(s.get("drops", "")), f"{s['ms_per_step']:.1f}")
    stdout_console().print(t)
