"""Table I of the paper on cyl30: feature sets 1–9 × {local GP, MLP, LSTM}, several seeds.

Episode-wise split (`SplitConfig(by="episode", seed=S)`): Γ trains on the *train* role, stops
early on *validation*, and is scored on the *test* role; each seed changes both the split and the
initialisation. Prints position RMSE per axis (the paper's convention, Euclidean / √2) and
Euclidean, orientation RMSE, mean ± std over seeds, with the paper's figures beside ours.
Results are appended to a JSON file as they come (``--out``), and finished entries are skipped on
a re-run, so a long run can be interrupted and resumed. ``--jobs N`` trains N entries at once on
local processes, ``--scheduler ADDRESS`` on a Dask cluster (`hapticpose.parallel`); each entry is
the same as in the sequential run (its own seed, ``--threads`` torch threads).

    nice python benchmarks/table1.py --seeds 0,1,2 --out /work/models/table1.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

#: The paper's Table I: comb → (GP, FC-NN, LSTM) as (position mm per axis, orientation deg).
PAPER_TABLE1 = {
    1: ((22.1, 20.1), (20.6, 19.8), (18.8, 18.1)),
    2: ((10.5, 8.7), (10.6, 6.8), (10.1, 6.8)),
    3: ((8.5, 8.0), (8.6, 5.9), (7.7, 6.1)),
    4: ((6.6, 8.8), (6.5, 6.1), (5.8, 6.0)),
    5: ((6.0, 7.3), (5.7, 6.0), (5.3, 5.5)),
    6: ((5.1, 7.0), (4.4, 5.2), (5.1, 4.9)),
    7: ((4.6, 5.5), (4.3, 5.1), (4.0, 5.0)),
    8: ((4.3, 5.3), (4.3, 5.0), (4.2, 4.8)),
    9: ((4.1, 4.9), (3.9, 4.4), (3.1, 3.0)),
}
MODEL_INDEX = {"gp": 0, "mlp": 1, "lstm": 2}


def load_object(name: str):  # noqa: ANN201
    """Unique episodes with a pose of one shared-data object."""
    from hapticpose.data import DEFAULT_DATA_DIR, load_episodes

    path = DEFAULT_DATA_DIR / "rollout_plans" / name
    if not path.exists():
        sys.exit(f"table: {path} not found (the shared dataset is needed)")
    return [ep for ep in load_episodes(path).episodes if ep.pose is not None]


def fit_and_score(episodes, number: int, backend: str, seed: int, test_sets=None,  # noqa: ANN001
                  members: int = 1, epochs: int = 0) -> dict:
    """Train Γ on the train role of ``episodes`` and score it on the test role (and others)."""
    from hapticpose.data import SplitConfig, feature_set, split_episodes
    from hapticpose.estimation.metrics import (
        orientation_rmse_deg,
        position_rmse_mm,
    )
    from hapticpose.estimation.observation import BACKENDS

    fs = feature_set(number)
    roles = split_episodes(episodes, SplitConfig(by="episode", seed=seed))
    model = BACKENDS[backend](fs, 5, **({} if backend == "gp" else {"members": members}))
    if epochs and hasattr(model, "fit_config"):
        model.fit_config.epochs = min(model.fit_config.epochs, epochs)
    t0 = time.perf_counter()
    model.fit(roles["train"], seed=seed, validation=roles["validation"])
    fit_s = time.perf_counter() - t0

    def score(eps) -> dict:  # noqa: ANN001
        pred = np.concatenate([model.predict(ep.features, ep.pose[0] if fs.glance else None)
                               for ep in eps])
        truth = np.concatenate([ep.pose for ep in eps])
        pos = position_rmse_mm(pred, truth)
        return {"position_rmse_mm": pos, "position_rmse_per_axis_mm": pos / np.sqrt(2),
                "orientation_rmse_deg": orientation_rmse_deg(pred, truth),
                "rows": int(truth.shape[0])}

    out = score(roles["test"]) | {"fit_s": fit_s, "train_rows":
                                  int(sum(len(e) for e in roles["train"]))}
    if test_sets:
        out["transfer"] = {name: score(eps) for name, eps in test_sets.items()}
    return out


def cached_object(name: str):  # noqa: ANN201
    """`load_object` once per worker process."""
    from hapticpose.parallel import process_cache

    return process_cache(("table-object", name), lambda: load_object(name))


def fit_entry(task: dict) -> dict:
    """One sweep entry in a worker; data read from the shared paths.

    ``task`` = object, number, backend, seed, members, epochs and ``transfer`` (objects whose test
    role is also scored).
    """
    from hapticpose.data import SplitConfig, split_episodes

    tests = {o: split_episodes(cached_object(o), SplitConfig(by="episode",
                                                             seed=task["seed"]))["test"]
             for o in task.get("transfer", ())}
    return fit_and_score(cached_object(task["object"]), task["number"], task["backend"],
                         task["seed"], tests or None, members=task["members"],
                         epochs=task["epochs"])


def run_entries(keys: list[str], tasks: list[dict], args: argparse.Namespace, results: dict,
                out: Path, show) -> None:  # noqa: ANN001
    """Fit the entries (in key order, through `hapticpose.parallel`), saving each as it ends."""
    import cloudpickle

    from hapticpose.data import DEFAULT_DATA_DIR
    from hapticpose.parallel import ParallelConfig, imap

    # workers import this file's functions by value (benchmarks/ is not an installed package)
    if fit_entry.__module__ != "__main__":  # __main__ is pickled by value anyway
        cloudpickle.register_pickle_by_value(sys.modules[fit_entry.__module__])
    cfg = ParallelConfig(jobs=args.jobs, scheduler=args.scheduler, threads=args.threads,
                         progress=False)
    for i, r in imap(fit_entry, tasks, keys, cfg, label="training",
                     paths=[str(DEFAULT_DATA_DIR / "rollout_plans")]):
        results[keys[i]] = r | {"settings": {"members": args.members, "epochs": args.epochs}}
        show(keys[i], results[keys[i]])
        save_results(out, results)


def load_results(path: Path) -> dict:
    """Results written so far (``{}`` when none)."""
    return json.loads(path.read_text()) if path.exists() else {}


def save_results(path: Path, results: dict) -> None:
    """Atomic write of the results JSON."""
    from hapticpose.data.store import atomic_write_json

    atomic_write_json(path, results)


def summarise(entries: list[dict], key: str) -> tuple[float, float]:
    """Mean and std over seeds of one metric."""
    vals = np.array([e[key] for e in entries])
    return float(vals.mean()), float(vals.std())


def print_table1(results: dict, models: list[str]) -> None:
    """Print ours (mean ± std over the seeds that finished) beside the paper's numbers."""
    print("\nTable I — cyl30, episode-wise split, test role; position per-axis mm "
          "(Euclidean/√2) / orientation deg; ours mean±std over seeds [Euclidean mm] | paper")
    header = f"{'set':>3} " + " ".join(f"{m:^44}" for m in models)
    print(header)
    for number in range(1, 10):
        cells = []
        for m in models:
            entries = [v for k, v in results.items() if k.startswith(f"{number}/{m}/")]
            paper = PAPER_TABLE1[number][MODEL_INDEX[m]]
            if not entries:
                cells.append(f"{'—':^30} | {paper[0]:4.1f}/{paper[1]:4.1f}")
                continue
            pa, ps = summarise(entries, "position_rmse_per_axis_mm")
            oa, os_ = summarise(entries, "orientation_rmse_deg")
            eu, _ = summarise(entries, "position_rmse_mm")
            cells.append(f"{pa:4.2f}±{ps:3.2f}/{oa:4.2f}±{os_:3.2f} [{eu:4.2f}] n={len(entries)}"
                         f" | {paper[0]:4.1f}/{paper[1]:4.1f}")
        print(f"{number:>3} " + " ".join(f"{c:<44}" for c in cells))


def add_budget_args(ap: argparse.ArgumentParser) -> None:
    """The training-budget options Tables I and II share (printed in their headers)."""
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--members", type=int, default=1,
                    help="networks averaged per MLP/LSTM (train's default is 3; 1 keeps the "
                         "table affordable on 2 shared cores)")
    ap.add_argument("--epochs", type=int, default=0,
                    help="cap the epochs of every network (0: the backends' defaults)")
    ap.add_argument("--print-only", action="store_true")
    ap.add_argument("--jobs", type=int, default=1, metavar="N",
                    help="entries trained at once on local processes (each --threads threads)")
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="train the entries on a Dask cluster (workers see the shared data)")


def main() -> None:
    """Run (or resume) the table and print it."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--sets", default="1,2,3,4,5,6,7,8,9")
    ap.add_argument("--models", default="lstm,mlp,gp")
    ap.add_argument("--out", default="table1.json")
    add_budget_args(ap)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    results = load_results(out)
    models = args.models.split(",")
    print(f"settings: episode-wise split (SplitConfig(by='episode', seed=S)), Γ on train, early "
          f"stopping on validation, scored on test; members={args.members}, epoch cap="
          f"{args.epochs or 'backend default'}, torch threads={args.threads}; seeds {args.seeds}."
          f" Entries already in {out} are reused (their settings are whatever produced them).",
          flush=True)
    if not args.print_only:
        keys, tasks = [], []
        for seed in [int(s) for s in args.seeds.split(",")]:
            for number in [int(s) for s in args.sets.split(",")]:
                for m in models:
                    key = f"{number}/{m}/{seed}"
                    if key not in results:
                        keys.append(key)
                        tasks.append({"object": "cyl30", "number": number, "backend": m,
                                      "seed": seed, "members": args.members,
                                      "epochs": args.epochs})

        def show(key: str, r: dict) -> None:
            print(f"{key}: {r['position_rmse_mm']:.2f} mm "
                  f"({r['position_rmse_per_axis_mm']:.2f} per axis), "
                  f"{r['orientation_rmse_deg']:.2f}°, fit {r['fit_s']:.0f} s", flush=True)

        run_entries(keys, tasks, args, results, out, show)
    print_table1(results, [m for m in ("gp", "mlp", "lstm") if m in models])


if __name__ == "__main__":
    main()
