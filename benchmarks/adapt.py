"""`hapticpose adapt` on N episodes, one thread: wall and CPU time, peak memory, where it goes.

Runs the command as a user would (a fresh process, ``OMP_NUM_THREADS=1``), ``--rounds`` times
into a temporary folder, and prints each round's wall time, CPU time, peak RSS and the
command's own breakdown (fine-tuning per component, calibration). Run it on an otherwise idle
machine: the target is ``adapt`` on 10 episodes in ≤ 60 s on one core.

Usage: python benchmarks/adapt.py --models BASE --data PATH... [--episodes 10] [--rounds 1]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one_round(args: argparse.Namespace, work: Path, k: int) -> dict:
    """One ``hapticpose adapt`` run: its wall time, CPU time, peak RSS and summary."""
    out, summary = work / f"adapted{k}", work / f"summary{k}.json"
    cmd = [sys.executable, "-m", "hapticpose", "adapt", "--models", args.models, "--data",
           *args.data, "--episodes-max", str(args.episodes), "--out", str(out),
           "--seed", str(args.seed), "--json", str(summary)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    run = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if run.returncode != 0:
        tail = run.stderr.strip().splitlines()[-1:] or ["(no output)"]
        raise SystemExit(f"adapt failed (exit {run.returncode}): {tail[0]}")
    return {"wall_s": wall,
            "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "peak_rss_mb": after.ru_maxrss / 1024.0,
            "adapt": json.loads(summary.read_text())["adapt"]}


def main(argv: list[str] | None = None) -> int:
    """Time the rounds and print them."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", required=True, help="the base model set")
    p.add_argument("--data", nargs="+", required=True, help="labelled episodes to adapt on")
    p.add_argument("--episodes", type=int, default=10, help="--episodes-max of the command")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.rounds < 1 or args.episodes < 2:
        p.error("--rounds must be ≥ 1 and --episodes ≥ 2")
    print(f"hapticpose adapt --episodes-max {args.episodes}, 1 thread, load average "
          f"{os.getloadavg()[0]:.2f} at the start (target: ≤ 60 s wall)")
    with tempfile.TemporaryDirectory(prefix="adapt-bench-") as tmp:
        for k in range(args.rounds):
            r = one_round(args, Path(tmp), k)
            t = r["adapt"]["timings_s"]
            parts = ", ".join(f"{name.removesuffix('_s')} {t[name]:.1f}"
                              for name in ("observation_s", "critic_s", "transition_s",
                                           "motion_s", "calibration_s") if name in t)
            print(f"round {k + 1}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU, peak RSS "
                  f"{r['peak_rss_mb']:.0f} MB; inside adapt {t['total_s']:.1f} s ({parts}) on "
                  f"{r['adapt']['fitted_episodes']} + {r['adapt']['held_out_episodes']} "
                  f"episodes", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
