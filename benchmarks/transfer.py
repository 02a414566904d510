"""Transfer to a new recording day or a new object, zero-shot and after `adapt` on k episodes.

Two families of cells, each over seeds (the seed changes the base's split and which episodes
`adapt` is given):

* **Leave-one-recording-day-out** on cyl30 (the day is in each file name, ``states_DD-MM-YYYY``;
  days with at least ``--min-day-episodes`` episodes): the base trains on the other days
  (episode-wise split); its own *test* role gives the in-session figure. On the held-out day
  ``adapt`` gets k ∈ ``--shots`` episodes and every figure is on the held-out day's episodes that
  no column was given (the same rows for every k).
* **Cross-object few-shot**: the base trains on one object; ``adapt`` gets k episodes of another
  (drawn from its non-test roles); the figures are on the target's *test* role, beside a set
  trained from scratch on all of the target's data (its own split, same seed).

Prints a transfer matrix (smoother position RMSE mm / coverage95) and the wall time of each
``adapt`` run. Results are appended to a JSON file as each cell finishes (``--out``); finished
cells and trained sets (under ``--work``) are reused on a re-run, so a run can be resumed.

    OMP_NUM_THREADS=1 nice python benchmarks/transfer.py --work /tmp/transfer \
        --out /tmp/transfer/results.json --seeds 0 --days 19-08-2021 --pairs cyl30:cyl20
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np

DAY_PATTERN = re.compile(r"states_(\d\d-\d\d-\d{4})_")
ESTIMATORS = ("observation", "smoother")


def episode_day(ep) -> str | None:  # noqa: ANN001
    """The recording day ``DD-MM-YYYY`` in an episode's file name (None when absent)."""
    m = DAY_PATTERN.search(str(ep.source or ep.name))
    return m.group(1) if m else None


def load_object(name: str) -> list:
    """Unique labelled episodes of one shared-data object."""
    from hapticpose.data import DEFAULT_DATA_DIR, load_episodes

    path = DEFAULT_DATA_DIR / "rollout_plans" / name
    if not path.exists():
        sys.exit(f"transfer: {path} not found (the shared dataset is needed)")
    return [ep for ep in load_episodes(path).episodes if ep.pose is not None]


def load_results(path: Path) -> dict:
    """Finished cells of a previous run (``{}`` when none)."""
    import json

    return json.loads(path.read_text()) if path.exists() else {}


def save_results(path: Path, results: dict) -> None:
    """Merge the results into the file, atomically (a killed run keeps the previous file).

    Cells another run wrote meanwhile are kept, so runs over different cells can share a file.
    """
    from hapticpose.data.store import atomic_write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    merged = load_results(path) | results
    results.update(merged)
    atomic_write_json(path, merged)


def scores(models, episodes, seed: int) -> dict:  # noqa: ANN001
    """Observation-only and smoother metrics pooled over ``episodes`` (no glance)."""
    from hapticpose.estimation.episode_runs import build_estimator, run_estimator
    from hapticpose.estimation.evaluation import score

    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for name in ESTIMATORS:
            est = build_estimator(name, models, seed)
            m = score(run_estimator(est, episodes, False, name), episodes)
            out[name] = {k: m[k] for k in ("position_rmse_mm", "orientation_rmse_deg",
                                           "coverage95", "nees")}
    out["episodes"] = len(episodes)
    out["rows"] = int(sum(len(e) for e in episodes))
    return out


def trained_set(work: Path, name: str, episodes, seed: int, members: int):  # noqa: ANN001
    """A model set trained on ``episodes`` (split by ``seed``), reused from ``work`` if there."""
    from hapticpose.errors import HapticposeError
    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.training import TrainConfig, train

    out = work / "sets" / name
    if (out / "manifest.json").exists():
        try:
            return ModelSet.load(out)
        except HapticposeError as exc:
            print(f"retraining {name}: {exc}", file=sys.stderr)
    t0 = time.perf_counter()
    models, _ = train(TrainConfig(out=str(out), seed=seed, members=members, progress=False),
                      episodes=episodes)
    print(f"trained {name} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return models


def pick(episodes, k: int, seed: int) -> list:  # noqa: ANN001
    """The first k episodes of a seeded order by content hash (nested: k=3 ⊂ k=10)."""
    order = sorted(episodes, key=lambda e: e.content_hash)
    idx = np.random.default_rng(seed).permutation(len(order))
    return [order[i] for i in idx[:k]]


def run_shots(results: dict, key: str, base, pool, report, shots, seed: int,  # noqa: ANN001
              base_pool, save, session=None, aligned_shots=()) -> None:  # noqa: ANN001
    """Cells ``key/k=K`` for K in ``shots``: adapt ``base`` on K episodes of ``pool``.

    ``base_pool``: episodes holding the base's validation and test roles (pooled into the
    calibration, `base_calibration_episodes`).
    ``session``: every episode of the new session or object (their features only), for the
    cells with the unlabelled alignment (None: no such cell); ``aligned_shots``: the k also
    adapted on aligned episodes.
    """
    from hapticpose.estimation.adapt import AdaptConfig, adapt_set, base_calibration_episodes
    from hapticpose.estimation.alignment import (
        AlignmentError,
        align_episodes,
        first_row_mean,
        session_offset,
        session_offset_of,
    )

    given = pick(pool, max(shots), seed)
    base_val = base_calibration_episodes(base, base_pool)
    offset = None
    if session is not None:
        # the session's FlX baseline from features only (every episode of it, no pose), against
        # the set's stored reference as --align-session does (an older base: its validation role)
        try:
            offset = session_offset_of(base, session)
        except AlignmentError:
            offset = session_offset(first_row_mean(base_val), session) if base_val else None
    cell = f"{key}/k=0-aligned"
    if offset is not None and cell not in results:
        results[cell] = scores(base, align_episodes(report, offset), seed) | {
            "offset": offset.tolist()}
        save()
        print(f"{cell}: {fmt(results[cell])}", file=sys.stderr)
    runs = [(k, False) for k in shots] + ([(k, True) for k in aligned_shots if k > 0]
                                          if offset is not None else [])
    for k, aligned in runs:
        cell = f"{key}/k={k}" + ("-aligned" if aligned else "")
        if cell in results:
            continue
        if k == 0:
            res = scores(base, report, seed)
        elif aligned:  # the session's FlX baseline aligned first, then adapted
            adapted, info = adapt_set(base, align_episodes(given[:k], offset),
                                      AdaptConfig(seed=seed), base_val)
            res = scores(adapted, align_episodes(report, offset), seed) | {
                "adapt": info["summary"]}
        else:
            t0, c0 = time.perf_counter(), time.process_time()
            adapted, info = adapt_set(base, given[:k], AdaptConfig(seed=seed), base_val)
            # CPU time beside wall time: on a shared machine the wall time is an upper bound
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            res = scores(adapted, report, seed) | {"adapt_s": wall, "adapt_cpu_s": cpu,
                                                   "load_average": os.getloadavg()[0],
                                                   "adapt": info["summary"]}
        results[cell] = res
        save()
        print(f"{cell}: {fmt(res)}", file=sys.stderr)


def fmt(res: dict) -> str:
    """'smoother RMSE / coverage95' of a cell."""
    s = res["smoother"]
    return f"{s['position_rmse_mm']:.2f} mm / {s['coverage95']:.2f}"


def print_matrix(results: dict, shots) -> None:  # noqa: ANN001
    """The transfer matrix: one row per (family, target), mean ± std over seeds."""
    rows: dict[str, dict[str, list]] = {}
    for key, res in results.items():
        parts = key.split("/")
        row, col = "/".join(p for i, p in enumerate(parts) if i != 1 and p != parts[-1]), \
            parts[-1]
        rows.setdefault(row, {}).setdefault(col, []).append(res)
    cols = ["in-session", "scratch", "k=0-aligned"] + [f"k={k}" for k in shots] + \
        [c for c in sorted({k.rsplit("/", 1)[-1] for k in results})
         if c.endswith("-aligned") and c != "k=0-aligned"]
    print("\nsmoother position RMSE mm / coverage95 (mean over seeds; n = seeds); "
          "observation-only RMSE in brackets")
    print(f"{'cell':<28}" + "".join(f"{c:>24}" for c in cols))
    for row, by_col in sorted(rows.items()):
        line = f"{row:<28}"
        for c in cols:
            vals = by_col.get(c, [])
            if not vals:
                line += f"{'—':>24}"
                continue
            rm = np.mean([v["smoother"]["position_rmse_mm"] for v in vals])
            cv = np.mean([v["smoother"]["coverage95"] for v in vals])
            ob = np.mean([v["observation"]["position_rmse_mm"] for v in vals])
            line += f"{f'{rm:.2f}/{cv:.2f} [{ob:.1f}] n={len(vals)}':>24}"
        print(line)
    walls = [(k, v) for k, v in results.items() if "adapt_s" in v]
    if walls:
        print("\nadapt time (wall / CPU of this process, 1 thread; load average):")
        for k, v in walls:
            cpu = f"{v['adapt_cpu_s']:.1f}" if "adapt_cpu_s" in v else "—"
            load = f"{v['load_average']:.1f}" if "load_average" in v else "—"
            print(f"  {k}: {v['adapt_s']:.1f} s / {cpu} s; load {load}")


def main(argv: list[str] | None = None) -> None:
    """Run (or resume) the cells asked for and print the matrix."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True, help="folder of the trained sets (reused)")
    p.add_argument("--out", required=True, help="results JSON (appended cell by cell)")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--shots", default="0,3,10")
    p.add_argument("--days", default="auto",
                   help="held-out cyl30 days (DD-MM-YYYY, comma-separated), 'auto' (every day "
                        "with enough episodes) or 'none'")
    p.add_argument("--min-day-episodes", type=int, default=30)
    p.add_argument("--pairs", default="cyl30:cyl20,cyl30:sqr,cyl20:cyl30",
                   help="base:target object pairs (comma-separated) or 'none'")
    p.add_argument("--members", type=int, default=0, help="Γ members of every trained set")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--aligned-shots", default="",
                   help="k values also run on aligned episodes (align, then adapt; "
                        "comma-separated)")
    p.add_argument("--no-alignment", action="store_true",
                   help="skip the zero-shot cells with the unlabelled session alignment")
    p.add_argument("--bases-only", action="store_true",
                   help="train and score the bases and from-scratch sets only")
    a = p.parse_args(argv)

    import torch

    from hapticpose.data import SplitConfig, split_episodes

    torch.set_num_threads(a.threads)
    aligned_shots = [int(k) for k in a.aligned_shots.split(",") if k]
    work, out = Path(a.work), Path(a.out)
    results = load_results(out)
    seeds = [int(s) for s in a.seeds.split(",")]
    shots = [int(k) for k in a.shots.split(",")]
    cache: dict[str, list] = {}

    def obj(name: str) -> list:
        if name not in cache:
            cache[name] = load_object(name)
        return cache[name]

    def save() -> None:
        save_results(out, results)

    if a.days != "none":
        eps = obj("cyl30")
        by_day: dict[str, list] = {}
        for ep in eps:
            by_day.setdefault(episode_day(ep), []).append(ep)
        days = ([d for d, v in sorted(by_day.items()) if d and len(v) >= a.min_day_episodes]
                if a.days == "auto" else a.days.split(","))
        for day in days:
            for seed in seeds:
                key = f"day/{seed}/cyl30-{day}"
                rest = [e for e in eps if episode_day(e) != day]
                held = by_day[day]
                base = trained_set(work, f"cyl30-without-{day}-s{seed}", rest, seed, a.members)
                if f"{key}/in-session" not in results:
                    test = split_episodes(rest, SplitConfig(seed=seed))["test"]
                    results[f"{key}/in-session"] = scores(base, test, seed)
                    save()
                    print(f"{key}/in-session: {fmt(results[f'{key}/in-session'])}",
                          file=sys.stderr)
                if a.bases_only:
                    continue
                given = {e.content_hash for e in pick(held, max(shots), seed)}
                report = [e for e in held if e.content_hash not in given]
                run_shots(results, key, base, held, report, shots, seed, rest, save,
                          held if not a.no_alignment else None, aligned_shots)

    if a.pairs != "none":
        for pair in a.pairs.split(","):
            src, dst = pair.split(":")
            for seed in seeds:
                key = f"object/{seed}/{src}->{dst}"
                roles = split_episodes(obj(dst), SplitConfig(seed=seed))
                test = roles["test"]
                scratch = trained_set(work, f"{dst}-s{seed}", obj(dst), seed, a.members)
                if f"{key}/scratch" not in results:
                    results[f"{key}/scratch"] = scores(scratch, test, seed)
                    save()
                    print(f"{key}/scratch: {fmt(results[f'{key}/scratch'])}", file=sys.stderr)
                base = trained_set(work, f"{src}-s{seed}", obj(src), seed, a.members)
                if a.bases_only:
                    continue
                pool = [e for r in ("train", "critic", "validation") for e in roles[r]]
                run_shots(results, key, base, pool, test, shots, seed, obj(src), save,
                          obj(dst) if not a.no_alignment else None, aligned_shots)
    print_matrix(results, shots)


if __name__ == "__main__":
    main()
