"""``hapticpose train / estimate / evaluate`` (DESIGN.md §8)."""

from __future__ import annotations

import argparse

from hapticpose._cli.common import stderr_console, stdout_console, write_json
from hapticpose._cli.parallel_args import add_parallel_arguments, parallel_config
from hapticpose.parallel import task_error_line


def register(sub: argparse._SubParsersAction) -> None:
    """Add the model commands."""
    p = sub.add_parser("train", help="train observation, critic and transition models")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH")
    p.add_argument("--object", default=None, metavar="NAME")
    p.add_argument("--features", type=int, default=7, metavar="N", help="feature set 1-9")
    p.add_argument("--observation", choices=("gp", "mlp", "lstm"), default="lstm")
    p.add_argument("--transition", choices=("gp", "mlp", "lstm"), default="mlp")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=0,
                   help="cap the epochs of every network (0: defaults)")
    p.add_argument("--members", type=int, default=0, metavar="M",
                   help="networks averaged in an MLP/LSTM Γ (0: the backend's default, 3); "
                        "1 is about 3x faster to train and to run batched, about 5%% less "
                        "accurate")
    angles = p.add_mutually_exclusive_group()
    angles.add_argument("--relative-angles", dest="relative_angles", action="store_const",
                        const=True, default=None,
                        help="MLP/LSTM Γ takes the actuator angles relative to the episode's "
                             "first row (the default for mlp and lstm: removes the angle "
                             "baseline that drifts between sessions; cyl30 validation: about "
                             "14%% less position error)")
    angles.add_argument("--raw-angles", dest="relative_angles", action="store_const",
                        const=False, help="feed Γ the raw actuator angles (the paper's input)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_train)

    p = sub.add_parser("estimate", help="estimate poses of episodes")
    p.add_argument("--models", required=True, metavar="DIR")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH")
    p.add_argument("--estimator", default="observation",
                   help="observation|ukf|pf|smoother|fixed-lag")
    p.add_argument("--glance", action="store_true", help="give the true pose of row 0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="FILE.npz")
    add_parallel_arguments(p)
    p.set_defaults(func=_estimate)

    p = sub.add_parser("evaluate", help="evaluate estimators against the true pose")
    p.add_argument("--models", required=True, metavar="DIR")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH")
    p.add_argument("--estimators", default="observation",
                   help="comma-separated list (observation,ukf,pf,smoother,fixed-lag)")
    p.add_argument("--glance", action="store_true", help="give the true pose of row 0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--plots", default=None, metavar="DIR",
                   help="write per-episode figures: path with 95%% ellipses, error and ±2σ")
    p.add_argument("--plot-every", type=int, default=25, metavar="N",
                   help="a 95%% ellipse every N steps in the path plots (default 25)")
    p.add_argument("--plot-episodes", type=int, default=6, metavar="N",
                   help="plot the first N episodes per estimator (0: every episode; default 6)")
    add_parallel_arguments(p)
    p.set_defaults(func=_evaluate)


def _train(a: argparse.Namespace) -> int:
    from hapticpose.estimation.training import TrainConfig, train

    cfg = TrainConfig(data=a.data, out=a.out, object=a.object, features=a.features,
                      observation=a.observation, transition=a.transition, seed=a.seed,
                      epochs=a.epochs, members=a.members,
                      relative_angles=a.relative_angles)
    _, report = train(cfg)
    val = report["validation_observation"]
    err = stderr_console()
    err.print(f"trained in {report['timings']['total_s']:.1f} s → {a.out}", highlight=False)
    err.print(f"split {report['split']['episodes']}; validation (observation only): "
              f"{val['position_rmse_mm']:.2f} mm, {val['orientation_rmse_deg']:.2f}°, "
              f"NEES {val['nees']:.2f}, coverage95 {val['coverage95']:.3f}; "
              f"motion prior kept: {report['motion']['kept']}", highlight=False)
    return 0


def _estimate(a: argparse.Namespace) -> int:
    from hapticpose.estimation.evaluation import EstimateConfig, estimate

    info = estimate(EstimateConfig(models=a.models, data=a.data, estimator=a.estimator,
                                   glance=a.glance, seed=a.seed, out=a.out,
                                   parallel=parallel_config(a)))
    err = stderr_console()
    for s in info.get("skipped", []):
        err.print(f"skipped {task_error_line(s['episode'], s['error'])}", highlight=False,
                  markup=False, soft_wrap=True)
    err.print(f"{info['episodes']} episodes, {info['rows']} rows → {info['out']}",
              highlight=False)
    return 1 if info["bad_files"] or info.get("skipped") else 0


def _evaluate(a: argparse.Namespace) -> int:
    from hapticpose.estimation.evaluation import EvaluateConfig, evaluate

    names = [n.strip() for n in a.estimators.split(",") if n.strip()]
    res = evaluate(EvaluateConfig(models=a.models, data=a.data, estimators=names,
                                  glance=a.glance, seed=a.seed, json=a.json, plots=a.plots,
                                  plot_every=a.plot_every, max_plots=a.plot_episodes,
                                  parallel=parallel_config(a)))
    for s in res.get("skipped", []):
        stderr_console().print(f"skipped {task_error_line(s['episode'], s['error'])}",
                               highlight=False, markup=False, soft_wrap=True)
    print_evaluation_table(res)
    if a.json:
        write_json(res, a.json)
    return 1 if res.get("skipped") else 0


def print_evaluation_table(res: dict) -> None:
    """Print an `evaluate` result (DESIGN §8 JSON) as one row per estimator."""
    from rich.table import Table

    t = Table(title=f"feature set {res['features']}, {res['episodes']} episodes, {res['rows']} "
                    f"rows ({res.get('excluded', 0)} training episodes excluded)"
                    + (", with glance" if res.get("glance") else ""))
    for col in ("estimator", "pos RMSE mm", "per-axis mm", "θ RMSE °", "NEES", "coverage95",
                "ms/step"):
        t.add_column(col, justify="left" if col == "estimator" else "right")
    for name, m in res["results"].items():
        t.add_row(name, f"{m['position_rmse_mm']:.2f}", f"{m['position_rmse_per_axis_mm']:.2f}",
                  f"{m['orientation_rmse_deg']:.2f}", f"{m['nees']:.2f}",
                  f"{m['coverage95']:.3f}", f"{m['ms_per_step']:.3f}")
    stdout_console().print(t)
