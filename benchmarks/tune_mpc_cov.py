"""Choose MPC-cov's stop constants and MPPI temperature by code on goals of other seeds.

Runs ``--goals`` reaches per tuning seed with MPC-cov's stop switched off (`tuning.NeverDone`:
each reach goes on until ``--max-steps``, a drop or an overload), then scores every stop rule
of the grid on those runs (`tuning.choose_stop_rule`: the actions do not depend on the rule, so
one run per goal holds every rule's outcome) and prints the table and the choice. The
temperature changes the actions, so each value of ``--temperatures`` gets runs of its own and
the (temperature, rule) pair is chosen together. The reported figures (``hapticpose reach
--seed 5``, `benchmarks/table3.py`) use other seeds.

    python benchmarks/tune_mpc_cov.py --models DIR --object cyl30 --seeds 101,102 --goals 20 \
        [--temperatures 0.1,0.3] [--gamma auto|exact|linear|stream] [--json out.json]
    python benchmarks/tune_mpc_cov.py --combine set7.json set9.json    # one choice for both
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np


def stop_free_runs(models: Path, object_name: str, seed: int, goals: int, gamma: str,
                   max_steps: int, data: tuple[Path, ...] = (), temperature: float | None = None
                   ) -> list:
    """``goals`` stop-free MPC-cov reaches of ``seed`` (the `reach` set-up, defaults kept).

    ``temperature``: MPC-cov's MPPI temperature (``None``: its default).
    """
    import torch

    from hapticpose.control import reach as reach_mod
    from hapticpose.control.runner import run_reaches
    from hapticpose.control.tuning import NeverDone
    from hapticpose.estimation.registry import make_estimator

    torch.set_num_threads(1)
    cfg = reach_mod.ReachConfig(models=models, object_name=object_name, goals=goals,
                                controller="mpc-cov", seed=seed, gamma_mode=gamma,
                                max_steps=max_steps, workspace_data=data,
                                **({} if temperature is None else {"temperature": temperature}))
    parts = reach_mod.ReachParts.of(cfg)            # gamma auto: what reach runs
    band = parts.band
    estimator = make_estimator(cfg.estimator, parts.models, seed=seed)

    def make_ctrl(hand):  # noqa: ANN001, ANN202
        ctrl = reach_mod.make_controller("mpc-cov", parts.rollout, hand, seed=seed,
                                         samples=cfg.samples, horizon=cfg.horizon,
                                         tolerance_mm=cfg.tolerance_mm, servo_signs=parts.signs,
                                         gamma_mode=parts.gamma_mode,
                                         temperature=cfg.temperature)
        ctrl.set_feature_band(band[0], band[1], cfg.band_weight_mm2)
        return NeverDone(ctrl)

    return run_reaches(lambda i: reach_mod.sim_hand(cfg, i), make_ctrl, estimator,
                       parts.sampler, goals, seed=seed, max_steps=max_steps,
                       use_glance=bool(parts.models.feature_set.glance),
                       tolerance_mm=cfg.tolerance_mm)


def print_rows(rows: list[dict], top: int = 15) -> None:
    """The ``top`` best-scoring rules, one line each."""
    print(f"  {'λ':>5s} {'margin':>6s} {'mean≤':>6s} {'pat.':>4s} {'Δe':>5s} {'success':>8s} "
          f"{'drops':>5s} {'error mm':>8s}")
    for row in sorted(rows, key=lambda r: (-r["success_rate"], r["drops"],
                                           r["goal_error_mm"]))[:top]:
        lam = f"{row['temperature']:5.2f}" if "temperature" in row else f"{'-':>5s}"
        print(f"  {lam} {row['region_margin_mm']:6.1f} {row['stop_mean_mm']:6.1f} "
              f"{row['patience']:4d} "
              f"{row['min_improvement_mm2']:5.2f} {100 * row['success_rate']:7.1f}% "
              f"{row['drops']:5d} {row['goal_error_mm']:8.2f}")


def combine(paths: list[Path]) -> int:
    """Pool the tables of earlier ``--json`` runs and print the one choice for all of them."""
    from hapticpose.control.tuning import pool_scored_rows

    docs = [json.loads(p.read_text()) for p in paths]
    best, rows = pool_scored_rows([(d["rows"], d["runs"]) for d in docs])
    print(f"MPC-cov stop rule and temperature pooled over {sum(d['runs'] for d in docs)} "
          f"stop-free reaches of {len(docs)} tables ({', '.join(str(p) for p in paths)})")
    print_rows(rows)
    print(f"  chosen: {describe(best)}")
    return 0


def describe(row: dict) -> str:
    """The chosen row's temperature (where the runs had one) and rule, in one line."""
    from hapticpose.control.tuning import rule_of

    lam = f"temperature {row['temperature']:g}, " if "temperature" in row else ""
    return f"{lam}{rule_of(row)}"


def main(argv: list[str] | None = None) -> int:
    """Print the grid's scores and the chosen rule."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, default=None)
    p.add_argument("--object", default="cyl30")
    p.add_argument("--seeds", default="101,102", help="tuning seeds (not the reported ones)")
    p.add_argument("--goals", type=int, default=20, help="goals per tuning seed")
    p.add_argument("--gamma", default="auto", choices=("auto", "exact", "linear", "stream"),
                   help="Γ of the runs (auto: what reach runs by default with this set)")
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--temperatures", default=None,
                   help="MPPI temperatures to run, comma-separated (default: MPC-cov's own "
                        "only); each gets its own stop-free runs")
    p.add_argument("--data", nargs="*", type=Path, default=())
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--combine", nargs="+", type=Path, default=None, metavar="JSON",
                   help="no runs: choose one rule for all the tables these --json files hold "
                        "(other model sets or seeds, the same grid), reaches pooled")
    args = p.parse_args(argv)
    if args.combine:
        return combine(args.combine)
    if args.models is None:
        p.error("--models is required (or --combine)")

    from hapticpose.control.reach import resolve_gamma_mode
    from hapticpose.control.tuning import best_scored_row, choose_stop_rule, rule_grid
    from hapticpose.estimation.models import ModelSet

    args.gamma = resolve_gamma_mode(args.gamma, ModelSet.load(args.models), str(args.models))

    temperatures = (None,) if args.temperatures is None else \
        tuple(float(t) for t in args.temperatures.split(","))
    grid = rule_grid(region_margin_mm=(0.0, 1.0), stop_mean_mm=(1.0, 1.5, 2.0, 3.0),
                     patience=(2, 3, 5, 8), min_improvement_mm2=(0.25, 0.5, 1.0))
    rows, ends, never = [], {}, {}
    for temperature in temperatures:
        runs = []
        for seed in (int(s) for s in args.seeds.split(",")):
            runs += stop_free_runs(args.models, args.object, seed, args.goals, args.gamma,
                                   args.max_steps, tuple(args.data), temperature)
        rows += choose_stop_rule(runs, grid, temperature)[1]
        for r in runs:
            ends[r.end] = ends.get(r.end, 0) + 1
        never[temperature] = float(np.mean([r.success for r in runs]))
    best = best_scored_row(rows)
    n_runs = len(runs)
    print(f"MPC-cov stop rule on {n_runs} stop-free reaches per temperature ({args.object}, "
          f"seeds {args.seeds}, Γ {args.gamma}, ≤ {args.max_steps} steps; run ends {ends}), "
          f"load average {os.getloadavg()[0]:.1f}")
    print_rows(rows)
    for temperature, rate in never.items():
        lam = "" if temperature is None else f" at temperature {temperature:g}"
        print(f"  without any stop{lam} (budget / drop ends every reach): {100 * rate:.0f}%")
    print(f"  chosen: {describe(best)}")
    if args.json is not None:
        args.json.write_text(json.dumps({"chosen": best, "rows": rows, "runs": n_runs,
                                         "ends": ends}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
