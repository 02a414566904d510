"""Scale-out: `evaluate`, `estimate` and `smooth` with 1 and N local workers and on a Dask cluster.

Each run is the real command in a fresh process (worker start-up and model loading included in
its wall time). Prints the wall times, the speed-up of N workers over 1, and whether every output
is identical to the 1-worker run (timings excepted). The cluster is started here as
``dask scheduler`` + ``dask worker --nworkers N --nthreads 1`` on this machine and stopped at the
end.

    # everything: shared cyl30, all objects
    nice python benchmarks/scale.py --models SET --rounds 3
    python benchmarks/scale.py --models SET --skip cluster --smooth-limit 100
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hapticpose.data import DEFAULT_DATA_DIR  # noqa: E402


def run(cmd: list[str], label: str) -> float:
    """Run ``python -m hapticpose cmd``; its wall time (s). Exits on failure."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "hapticpose", *cmd], env=env, cwd=ROOT,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"scale: {label} failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    return wall


def npz_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of the npz file at ``path``, by key."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def same_npz(a: Path, b: Path) -> bool:
    """Same keys, dtypes and values, bit for bit."""
    x, y = npz_arrays(a), npz_arrays(b)
    return x.keys() == y.keys() and all(
        x[k].dtype == y[k].dtype and x[k].shape == y[k].shape
        and np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f") for k in x)


def same_eval(a: Path, b: Path) -> bool:
    """Same evaluate JSON once the timings are removed."""
    def load(p: Path) -> dict:
        res = json.loads(p.read_text())
        for m in res["results"].values():
            m.pop("ms_per_step", None)
        return res
    return load(a) == load(b)


def same_tree(a: Path, b: Path) -> bool:
    """The same ``*.npz`` files below ``a`` and ``b`` (relative paths), each `same_npz`."""
    fa = sorted(p.relative_to(a) for p in a.rglob("*.npz"))
    fb = sorted(p.relative_to(b) for p in b.rglob("*.npz"))
    return fa == fb and all(same_npz(a / f, b / f) for f in fa)


def smooth_inputs(data: Path, limit: int, work: Path) -> list[str]:
    """The smoothing inputs: every unique episode below ``data`` (or the first ``limit``).

    With a limit, the first ``limit`` unique files are linked into one folder so both runs
    see the same list.
    """
    if not limit:
        return [str(data)]
    from hapticpose.data import load_episodes

    eps = load_episodes(data).episodes[:limit]
    sub = work / "smooth_inputs"
    sub.mkdir()
    for i, ep in enumerate(eps):
        (sub / f"{i:04d}_{Path(ep.source).name}").symlink_to(ep.source)
    return [str(sub)]


class Cluster:
    """``dask scheduler`` + ``dask worker --nworkers N`` started here (stopped on exit)."""

    def __init__(self, workers: int, work: Path):
        self.workers, self.file = workers, work / "scheduler.json"
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> str:
        dask = [sys.executable, "-m", "dask", "scheduler"]
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        log = open(self.file.with_suffix(".log"), "w")  # noqa: SIM115
        self.procs.append(subprocess.Popen(dask + ["--scheduler-file", str(self.file),
                                                   "--port", "0", "--dashboard-address", ":0"],
                                           env=env, stdout=log, stderr=log))
        deadline = time.monotonic() + 120
        while not self.file.exists():
            if time.monotonic() > deadline:
                sys.exit("scale: the dask scheduler did not start")
            time.sleep(0.2)
        time.sleep(0.5)
        self.procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", "--scheduler-file",
             str(self.file), "--nworkers", str(self.workers), "--nthreads", "1",
             "--no-dashboard"], env=env, stdout=log, stderr=log))
        address = json.loads(self.file.read_text())["address"]
        from distributed import Client

        with Client(address) as c:
            c.wait_for_workers(self.workers, timeout=180)
        return address

    def __exit__(self, *exc: object) -> None:
        for p in reversed(self.procs):
            p.terminate()
        for p in reversed(self.procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def main() -> None:
    """Run the comparisons and print them."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", required=True,
                    help="a model set trained on the shared cyl30 (`hapticpose train`)")
    ap.add_argument("--data", default=str(DEFAULT_DATA_DIR / "rollout_plans" / "cyl30"))
    ap.add_argument("--evaluate-estimators", default="pf,fixed-lag,smoother",
                    help="as `evaluate --estimators` (default: its default)")
    ap.add_argument("--estimate-estimator", default="smoother")
    ap.add_argument("--smooth-data", default=str(DEFAULT_DATA_DIR / "rollout_plans"))
    ap.add_argument("--smooth-limit", type=int, default=0,
                    help="smooth only the first N unique episodes (0: all)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1,
                    help="1-worker and N-worker runs alternated this many times; medians "
                         "printed (the machine's speed drifts over minutes)")
    ap.add_argument("--skip", default="", help="comma list of: evaluate,estimate,cluster,smooth")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    n = args.jobs
    with tempfile.TemporaryDirectory(prefix="hapticpose-scale-") as tmp:
        work = Path(tmp)
        ev = ["evaluate", "--models", args.models, "--data", args.data, "--estimators",
              args.evaluate_estimators]
        es = ["estimate", "--models", args.models, "--data", args.data, "--estimator",
              args.estimate_estimator]
        rows = []

        def compare(name: str, cmd: list[str], out_flag: str, suffix: str, same) -> dict:
            t1s, tns, ok = [], [], True
            for _ in range(args.rounds):
                t1s.append(run(cmd + [out_flag, str(work / f"{name}1{suffix}")],
                               f"{name} --jobs 1"))
                tns.append(run(cmd + [out_flag, str(work / f"{name}{n}{suffix}"), "--jobs",
                                      str(n)], f"{name} --jobs {n}"))
                ok = ok and same(work / f"{name}1{suffix}", work / f"{name}{n}{suffix}")
            t1, tn = float(np.median(t1s)), float(np.median(tns))
            row = {"what": name, "t1": t1, "tn": tn, "identical": ok}
            rounds = (f" (median of {args.rounds} alternated rounds; per round "
                      + ", ".join(f"{a / b:.2f}x" for a, b in zip(t1s, tns, strict=True)) + ")"
                      if args.rounds > 1 else "")
            print(f"{name:>9}: 1 worker {t1:7.1f} s, {n} workers {tn:7.1f} s, "
                  f"speed-up {t1 / tn:4.2f}x, identical: {'yes' if ok else 'NO'}{rounds}",
                  flush=True)
            rows.append(row)
            return row

        print(f"scale-out on {os.cpu_count()} cores; models {args.models}; data {args.data}; "
              f"evaluate --estimators {args.evaluate_estimators}; estimate --estimator "
              f"{args.estimate_estimator}; one torch/BLAS thread per worker", flush=True)
        if "evaluate" not in skip:
            compare("evaluate", ev, "--json", ".json", same_eval)
            res = json.loads((work / "evaluate1.json").read_text())
            par = json.loads((work / f"evaluate{n}.json").read_text())
            # each row's wall time inside its task: how much a task slows when all cores work
            slow = ", ".join(
                f"{name} {m['ms_per_step']:.2f} → {par['results'][name]['ms_per_step']:.2f} ms "
                f"({par['results'][name]['ms_per_step'] / m['ms_per_step']:.2f}×)"
                for name, m in res["results"].items())
            print(f"           time per row inside the tasks, 1 → {n} workers: {slow}",
                  flush=True)
            for name, m in res["results"].items():
                print(f"           {name}: {m['position_rmse_mm']:.2f} mm "
                      f"({m['position_rmse_per_axis_mm']:.2f} per axis), "
                      f"{m['orientation_rmse_deg']:.2f}°, NEES {m['nees']:.2f}, coverage95 "
                      f"{m['coverage95']:.3f} on {res['episodes']} episodes, {res['rows']} rows",
                      flush=True)
        if "estimate" not in skip:
            compare("estimate", es, "--out", ".npz", same_npz)
        if "cluster" not in skip:
            with Cluster(n, work) as address:
                print(f"  cluster: dask scheduler {address} + dask worker --nworkers {n} "
                      f"--nthreads 1", flush=True)
                for name, cmd, flag, suffix, same in (
                        ("evaluate", ev, "--json", ".json", same_eval),
                        ("estimate", es, "--out", ".npz", same_npz)):
                    if name in skip:
                        continue
                    ref = work / f"{name}1{suffix}"
                    if not ref.exists():
                        run(cmd + [flag, str(ref)], f"{name} --jobs 1")
                    out = work / f"{name}_cluster{suffix}"
                    t = run(cmd + [flag, str(out), "--scheduler", address], f"{name} cluster")
                    print(f"{name:>9}: Dask cluster ({n} workers) {t:7.1f} s, identical to "
                          f"1 worker: {'yes' if same(ref, out) else 'no'}", flush=True)
        if "smooth" not in skip:
            inputs = smooth_inputs(Path(args.smooth_data), args.smooth_limit, work)
            from hapticpose.data import load_episodes

            count = len(load_episodes(inputs).episodes)
            print(f"   smooth: {count} unique episodes below {args.smooth_data}", flush=True)
            cmd = ["smooth", *inputs, "--models", args.models]
            compare("smooth", cmd, "--out", "", same_tree)


if __name__ == "__main__":
    main()
