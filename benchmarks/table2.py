"""Table II of the paper on the other shared objects (sets 7, 9) + a cross-object transfer matrix.

For each object, Γ trains on its *train* role (episode-wise split, seed S), stops early on its
*validation* role and is scored on its own *test* role; the same model is then scored on the
*test* role of every other object (transfer: train on one object, test on each other one).
Position per axis (Euclidean/√2, the paper's convention) / orientation, paper's figures beside
ours. Note the sessions differ by object (motor offsets, DATA README), and the features are fed
raw, so transfer also measures the session shift. Resumable like table1.py; ``--jobs N`` /
``--scheduler ADDRESS`` as there.

    nice python benchmarks/table2.py --seeds 0 --out /work/models/table2.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from table1 import (  # noqa: E402
    add_budget_args,
    load_results,
    run_entries,
    summarise,
)

#: The paper's Table II: (object, comb) → (GP, FC-NN, LSTM) as (mm per axis, deg).
PAPER_TABLE2 = {
    ("cyl20", 7): ((5.1, 7.0), (4.6, 7.2), (4.4, 7.1)),
    ("cyl20", 9): ((4.8, 6.5), (4.0, 6.0), (4.0, 5.3)),
    ("sqr", 7): ((5.6, 10.7), (5.0, 11.6), (4.6, 11.3)),
    ("sqr", 9): ((5.1, 6.7), (4.6, 7.5), (4.4, 6.1)),
    ("ellipse", 7): ((7.5, 30.1), (7.4, 26.1), (6.2, 17.4)),
    ("ellipse", 9): ((3.8, 5.7), (4.3, 6.0), (4.0, 5.6)),
    ("crescent", 7): ((6.2, 27.3), (7.6, 28.2), (7.2, 21.6)),
    ("crescent", 9): ((5.8, 6.8), (5.1, 9.6), (4.5, 7.3)),
    ("cyl30", 7): ((4.6, 5.5), (4.3, 5.1), (4.0, 5.0)),
    ("cyl30", 9): ((4.1, 4.9), (3.9, 4.4), (3.1, 3.0)),
}
OBJECTS = ("cyl30", "cyl20", "sqr", "ellipse", "crescent")
MODEL_INDEX = {"gp": 0, "mlp": 1, "lstm": 2}


def print_tables(results: dict, models: list[str], objects: list[str]) -> None:
    """Table II and the transfer matrices from the results so far."""
    print("\nTable II — test role of each object; per-axis mm / deg, ours mean±std over seeds "
          "[Euclidean mm] | paper")
    for obj in objects:
        for number in (7, 9):
            cells = []
            for m in models:
                entries = [v for k, v in results.items()
                           if k.startswith(f"{obj}/{number}/{m}/")]
                paper = PAPER_TABLE2[(obj, number)][MODEL_INDEX[m]]
                if not entries:
                    cells.append(f"{'—':^26} | {paper[0]:4.1f}/{paper[1]:4.1f}")
                    continue
                pa, ps = summarise(entries, "position_rmse_per_axis_mm")
                oa, os_ = summarise(entries, "orientation_rmse_deg")
                eu, _ = summarise(entries, "position_rmse_mm")
                cells.append(f"{pa:4.2f}±{ps:3.2f}/{oa:5.2f}±{os_:4.2f} [{eu:4.2f}] | "
                             f"{paper[0]:4.1f}/{paper[1]:4.1f}")
            print(f"{obj:>9} {number} " + "  ".join(f"{c:<44}" for c in cells))
    for m in models:
        for number in (7, 9):
            print(f"\nTransfer, {m}, set {number}: rows = trained on, columns = tested on "
                  f"(test role), per-axis mm / deg")
            print(f"{'':>9} " + " ".join(f"{o:>14}" for o in objects))
            for a in objects:
                entries = [v for k, v in results.items() if k.startswith(f"{a}/{number}/{m}/")]
                if not entries:
                    continue
                cells = []
                for b in objects:
                    src = [e if a == b else e["transfer"].get(b) for e in entries]
                    src = [s for s in src if s]
                    if not src:
                        cells.append(f"{'—':>14}")
                        continue
                    pa = np.mean([s["position_rmse_per_axis_mm"] for s in src])
                    oa = np.mean([s["orientation_rmse_deg"] for s in src])
                    cells.append(f"{pa:6.1f}/{oa:6.1f}")
                print(f"{a:>9} " + " ".join(f"{c:>14}" for c in cells))


def main() -> None:
    """Run (or resume) the tables and print them."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--models", default="lstm,mlp,gp")
    ap.add_argument("--sets", default="7,9")
    ap.add_argument("--out", default="table2.json")
    add_budget_args(ap)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    results = load_results(out)
    objects = args.objects.split(",")
    models = args.models.split(",")
    print(f"settings: episode-wise split per object (seed S), Γ on train, early stopping on "
          f"validation, scored on the test role of every object; members={args.members}, epoch "
          f"cap={args.epochs or 'backend default'}, torch threads={args.threads}; seeds "
          f"{args.seeds}. Features fed raw (no per-session calibration).", flush=True)
    if not args.print_only:
        keys, tasks = [], []
        for seed in [int(s) for s in args.seeds.split(",")]:
            for m in models:        # backend outermost: a cut-short run has whole rows
                for number in [int(s) for s in args.sets.split(",")]:
                    for obj in objects:
                        key = f"{obj}/{number}/{m}/{seed}"
                        if key not in results:
                            keys.append(key)
                            tasks.append({"object": obj, "number": number, "backend": m,
                                          "seed": seed, "members": args.members,
                                          "epochs": args.epochs,
                                          "transfer": [o for o in objects if o != obj]})

        def show(key: str, r: dict) -> None:
            print(f"{key}: {r['position_rmse_per_axis_mm']:.2f} mm per axis, "
                  f"{r['orientation_rmse_deg']:.2f}°, fit {r['fit_s']:.0f} s", flush=True)

        run_entries(keys, tasks, args, results, out, show)
    print_tables(results, [m for m in ("gp", "mlp", "lstm") if m in models], objects)


if __name__ == "__main__":
    main()
