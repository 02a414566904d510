"""``hapticpose demo``: the main job end to end on the embedded default (the simulator).

Stages: collect random-action episodes in the MuJoCo hand → train observation, critic and
transition models → evaluate every estimator on the held-out episodes (tables + plots) →
closed-loop goal reaching with the covariance-aware MPC and haptic servoing (tables + plots).
With ``--data PATH`` the published dataset (or a store) replaces the simulated episodes; reaching
then still runs in the simulator, on models trained from simulated data, since models learned
on the real hand do not drive the simulated one.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

from hapticpose._cli.common import COUNT0, COUNT1, SEED


@dataclass
class DemoConfig:
    """Options of ``demo``.

    Attributes:
        data: published dataset or store to use instead of simulated data (optional).
        object: object to collect / train on.
        out: where data, models, tables (JSON) and plots are written.
        episodes: simulated episodes to collect.
        goals: goals per controller in the reaching stage (0 skips it).
        controllers: controllers compared in the reaching stage.
        estimators: estimators compared in the estimation stage.
        seed: seeds every stage.
        reach_features: feature set of the models the reaching stage runs on (9: with the
            glance, which the simulator knows).
        epochs: cap on every network's training epochs (0: each backend's default); for quick
            checks, not for results.
    """

    data: list[str] | None = None
    object: str = "cyl30"
    out: str = "demo_out"
    episodes: int = 60
    goals: int = 4
    controllers: tuple[str, ...] = ("hs", "mpc-cov")
    estimators: tuple[str, ...] = ("observation", "ukf", "pf", "fixed-lag", "smoother")
    seed: int = 0
    epochs: int = 0
    reach_features: int = 9


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` command."""
    p = sub.add_parser("demo", help="the main job end to end on an embedded default (simulator)")
    p.add_argument("--data", nargs="+", metavar="PATH", default=None,
                   help="estimate on this dataset (published pickles or a store) instead of "
                        "simulated episodes")
    p.add_argument("--object", default="cyl30")
    p.add_argument("--out", default="demo_out", metavar="DIR")
    p.add_argument("--episodes", type=COUNT1, default=DemoConfig.episodes,
                   help="simulated episodes to collect")
    p.add_argument("--goals", type=COUNT0, default=DemoConfig.goals,
                   help="goals per controller (0 skips reaching)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--epochs", type=COUNT0, default=0,
                   help="cap every network's training epochs (0: defaults; quick checks only)")
    p.set_defaults(func=lambda a: run_demo(DemoConfig(
        data=a.data, object=a.object, out=a.out, episodes=a.episodes, goals=a.goals,
        seed=a.seed, epochs=a.epochs)))


def run_demo(cfg: DemoConfig) -> int:
    """Run every stage, printing each stage's table; returns the exit status."""
    from hapticpose._cli.common import stdout_console, write_json
    from hapticpose._cli.data import print_summary_table
    from hapticpose.data import check_output, load_episodes, summarize

    con = stdout_console()
    out = check_output(cfg.out, kind="dir", inputs=cfg.data or ())
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    report: dict = {"config": {k: v for k, v in vars(cfg).items()}}

    sim_data = out / "sim_data"
    if cfg.data is None or cfg.goals > 0:
        con.rule(f"1. collect {cfg.episodes} simulated episodes ({cfg.object})")
        _collect(cfg, sim_data)
    data_paths = cfg.data or [str(sim_data)]
    summary = summarize(load_episodes(data_paths))
    print_summary_table(summary)
    report["data"] = {k: v for k, v in summary.items() if k != "errors"}

    con.rule("2. train observation, critic and transition models")
    models_dir = out / "models"
    report["train"] = _train(cfg, data_paths, models_dir)

    con.rule("3. estimate the pose of held-out episodes")
    report["estimation"] = _evaluate(cfg, models_dir, data_paths, out)

    if cfg.goals > 0:
        reach_models = models_dir
        if cfg.data is not None or cfg.reach_features != 7:
            # Reaching runs in the simulator, so it needs models of the simulated hand; with the
            # glance set (9) the simulator's known first pose anchors the estimate, which is what
            # lets the covariance-aware MPC stop on its 95% region (benchmarks/table3.py).
            con.rule(f"4a. train feature-set-{cfg.reach_features} models on simulated data "
                     "for closed-loop reaching")
            reach_models = out / "reach_models"
            _train(cfg, [str(sim_data)], reach_models, features=cfg.reach_features)
        con.rule(f"4. reach {cfg.goals} random goals in the simulator")
        report["reach"] = _reach(cfg, reach_models, out)

    report["wall_s"] = time.perf_counter() - t_start
    write_json(report, str(out / "demo.json"))
    plots = sorted(p.relative_to(out) for p in out.rglob("*.png"))
    con.rule("done")
    con.print(f"{report['wall_s']:.0f} s; tables in {out / 'demo.json'}; "
              f"{len(plots)} plots under {out}/", highlight=False)
    for p in plots[:12]:
        con.print(f"  {out / p}", highlight=False)
    return 0


def _collect(cfg: DemoConfig, store_dir: Path) -> None:
    import shutil

    from hapticpose.drivers.sim.collect import CollectConfig, collect

    # Always collect afresh (about 10 s): a store left by an earlier run may come from an older
    # simulator or other settings, and models trained on it would not match this run's hand.
    shutil.rmtree(store_dir, ignore_errors=True)
    collect(CollectConfig(object_name=cfg.object, episodes=cfg.episodes, out=str(store_dir),
                          seed=cfg.seed))


def _train(cfg: DemoConfig, data: list[str], models_dir: Path, features: int = 7) -> dict:
    from hapticpose._cli.common import stdout_console
    from hapticpose.estimation.training import TrainConfig, train

    _, report = train(TrainConfig(data=list(data), out=str(models_dir), object=cfg.object,
                                  features=features, observation="lstm", seed=cfg.seed,
                                  epochs=cfg.epochs, stream_gamma=False))
    val = report["validation_observation"]
    stdout_console().print(
        f"trained in {report['timings']['total_s']:.1f} s → {models_dir}; validation "
        f"(observation only): {val['position_rmse_mm']:.2f} mm, "
        f"{val['orientation_rmse_deg']:.2f}°, NEES {val['nees']:.2f}, "
        f"coverage95 {val['coverage95']:.3f}", highlight=False)
    return report


def _evaluate(cfg: DemoConfig, models_dir: Path, data: list[str], out: Path) -> dict:
    from hapticpose._cli.models import print_evaluation_table
    from hapticpose.estimation.evaluation import EvaluateConfig, evaluate

    res = evaluate(EvaluateConfig(models=str(models_dir), data=list(data),
                                  estimators=list(cfg.estimators), seed=cfg.seed,
                                  plots=str(out / "plots" / "estimation"), max_plots=3))
    print_evaluation_table(res)
    return res


def _reach(cfg: DemoConfig, models_dir: Path, out: Path) -> dict:
    from hapticpose._cli.control import print_reach_table
    from hapticpose.control.plots import plot_reaches
    from hapticpose.control.reach import ReachConfig, reach

    results = {}
    for name in cfg.controllers:
        # Linearised Γ on the MPC's predicted windows: several times cheaper than the LSTM on all
        # m × H windows (its speed and accuracy: benchmarks/mpc.py).
        summary, outcomes = reach(ReachConfig(models=models_dir, object_name=cfg.object,
                                              goals=cfg.goals, controller=name, seed=cfg.seed,
                                              gamma_mode="linear"))
        plot_reaches(outcomes, out / "plots" / "reach", f"{cfg.object}_{name}")
        results[name] = summary
    print_reach_table(list(results.values()))
    return results
