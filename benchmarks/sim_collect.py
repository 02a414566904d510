"""`hapticpose sim collect` with 1 and N local jobs: wall time, rate and whether the episodes match.

Usage: python benchmarks/sim_collect.py [--object cyl30] [--episodes 60] [--jobs 2] [--seed 11]
Run it on an otherwise idle machine (each job takes one core).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def collect(out: Path, args: argparse.Namespace, jobs: int) -> float:
    """Wall time (s) of one `sim collect` into ``out`` with ``jobs`` local jobs."""
    cmd = [sys.executable, "-m", "hapticpose", "sim", "collect", "--object", args.object,
           "--episodes", str(args.episodes), "--seed", str(args.seed), "--out", str(out),
           "--jobs", str(jobs)]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - start


def same_episodes(a: Path, b: Path) -> bool:
    """Whether two stores hold the same episode files with equal arrays."""
    fa, fb = sorted(a.rglob("*.npz")), sorted(b.rglob("*.npz"))
    if [f.relative_to(a) for f in fa] != [f.relative_to(b) for f in fb] or not fa:
        return False
    for x, y in zip(fa, fb, strict=True):
        with np.load(x, allow_pickle=False) as za, np.load(y, allow_pickle=False) as zb:
            if set(za.files) != set(zb.files):
                return False
            if any(not np.array_equal(za[k], zb[k]) for k in za.files):
                return False
    return True


def main() -> None:
    """Print the two timings, the speed-up and the identity check."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="cyl30")
    p.add_argument("--episodes", type=int, default=60)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--seed", type=int, default=11)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        one, many = Path(tmp) / "one", Path(tmp) / "many"
        t1 = collect(one, args, 1)
        tn = collect(many, args, args.jobs)
        print(f"sim collect {args.object}, {args.episodes} episodes: --jobs 1 {t1:.1f} s "
              f"({args.episodes / t1:.2f} episodes/s), --jobs {args.jobs} {tn:.1f} s "
              f"({args.episodes / tn:.2f} episodes/s): {t1 / tn:.2f}x; identical episodes: "
              f"{'yes' if same_episodes(one, many) else 'NO'}")


if __name__ == "__main__":
    main()
