"""Table III in simulation: every controller on sim cyl30, ellipse and crescent, beside the paper.

Each (object, controller) cell is one `hapticpose.control.reach.reach` run (the same library call
as ``hapticpose reach``) on models trained on simulated data of that object (``sim collect`` →
``hapticpose train``). Results are written after every cell (atomic JSON), so an interrupted run
keeps what finished; ``--resume`` skips cells already in the JSON.

    /work/venv/bin/python benchmarks/table3.py --models cyl30=DIR ellipse=DIR crescent=DIR \
        [--goals 50] [--controllers ol,hs,...] [--samples 1000] [--gamma auto] \
        [--json results.json] [--resume]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: The paper's hardware Table III: (goal error mm or None, path length mm, success %).
PAPER = {
    "cyl30": {"ol": (6.7, 15.4, 40), "hs": (6.9, 19.0, 60), "mpc": (5.0, 36.8, 58),
              "mpc-critic": (4.7, 41.6, 70), "vs": (None, 30.6, 73), "mpc-vis": (None, 41.2, 82)},
    "ellipse": {"ol": (7.8, 14.5, 38), "hs": (7.1, 17.9, 56), "mpc": (7.0, 29.4, 60),
                "mpc-critic": (6.5, 33.5, 74), "vs": (None, 36.6, 78),
                "mpc-vis": (None, 37.5, 80)},
    "crescent": {"ol": (8.2, 16.0, 40), "hs": (8.8, 28.7, 60), "mpc": (7.5, 31.2, 58),
                 "mpc-critic": (7.3, 36.5, 70), "vs": (None, 37.5, 70),
                 "mpc-vis": (None, 39.5, 76)},
}
ORDER = ("ol", "hs", "mpc", "mpc-critic", "mpc-cov", "vs", "mpc-vis")


def print_table(results: dict) -> None:
    """Print our figures beside the paper's."""
    print(f"{'object':9s} {'method':11s} | {'goal err mm':>13s} {'path mm':>13s} {'success':>8s}"
          f" {'drops':>5s} {'ms/step':>7s} {'s/goal':>6s} | paper: {'err':>4s} {'path':>5s}"
          f" {'succ':>5s}")
    for obj, cells in results.items():
        for ctrl in ORDER:
            r = cells.get(ctrl)
            if r is None:
                continue
            p = PAPER.get(obj, {}).get(ctrl)
            paper = "   –     –     –" if p is None else (
                f"{'–' if p[0] is None else p[0]:>4} {p[1]:5.1f} {p[2]:4d}%")
            print(f"{obj:9s} {ctrl:11s} | {r['goal_error_mm']['mean']:5.1f} ± "
                  f"{r['goal_error_mm']['std']:4.1f} {r['path_length_mm']['mean']:6.1f} ± "
                  f"{r['path_length_mm']['std']:4.1f} {100 * r['success_rate']:7.0f}% "
                  f"{r['drops']:5d} {r['ms_per_step']:7.1f} "
                  f"{r.get('wall_s', float('nan')) / r['goals']:6.1f} |        {paper}   "
                  f"(n={r['goals']})")


def main(argv: list[str] | None = None) -> int:
    """Run the cells and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", required=True, help="OBJECT=DIR pairs")
    p.add_argument("--goals", type=int, default=50)
    p.add_argument("--controllers", default=",".join(ORDER))
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--estimator", default="pf")
    p.add_argument("--gamma", default="auto", choices=("auto", "exact", "linear", "stream"),
                   help="Γ on the MPC predictions (default auto, as `hapticpose reach`: the "
                        "set's stream Γ where it has one, else exact)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", nargs="*", default=(), help="OBJECT=PATH goal-workspace data")
    p.add_argument("--json", type=Path, default=Path("table3_results.json"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--print-only", action="store_true", help="print the table from --json")
    args = p.parse_args(argv)

    from hapticpose.data.store import atomic_write_json

    results: dict = json.loads(args.json.read_text()) if (
        (args.resume or args.print_only) and args.json.exists()) else {}
    if args.print_only:
        print_table(results)
        return 0
    from hapticpose.control.reach import ReachConfig, reach

    models = dict(kv.split("=", 1) for kv in args.models)
    data = dict(kv.split("=", 1) for kv in args.data)
    for obj, mdir in models.items():
        for ctrl in args.controllers.split(","):
            if ctrl in results.get(obj, {}):
                continue
            cfg = ReachConfig(models=Path(mdir), object_name=obj, goals=args.goals,
                              controller=ctrl, seed=args.seed, estimator=args.estimator,
                              samples=args.samples, horizon=args.horizon,
                              max_steps=args.max_steps, gamma_mode=args.gamma,
                              workspace_data=(Path(data[obj]),) if obj in data else ())
            summary, _ = reach(cfg)
            results.setdefault(obj, {})[ctrl] = summary
            atomic_write_json(args.json, results)
            print(f"{obj} {ctrl}: success {100 * summary['success_rate']:.0f}% "
                  f"({summary['goals']} goals, {summary['wall_s']:.0f} s, "
                  f"{summary['wall_s'] / summary['goals']:.1f} s per goal)", file=sys.stderr,
                  flush=True)
    print_table(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
