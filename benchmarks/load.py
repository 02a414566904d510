"""Seconds to load the whole published dataset from its pickles vs from the project's own store.

Usage: python benchmarks/load.py [DATA_DIR] [--repeats N]
Converts the dataset into a temporary store first, then times warm loads of each (best of N).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from hapticpose.data import DEFAULT_DATA_DIR, EpisodeStore, load_episodes


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark and print the figures; returns them."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("data", nargs="?", default=str(DEFAULT_DATA_DIR))
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    first = load_episodes(args.data)
    with tempfile.TemporaryDirectory() as tmp:
        store = EpisodeStore(Path(tmp) / "store")
        store.write(first.episodes)
        pickles_s = _best_of(lambda: load_episodes(args.data), args.repeats)
        store_s = _best_of(lambda: load_episodes(store.root), args.repeats)
        again = load_episodes(store.root)
    assert len(again.episodes) == len(first.episodes)
    rows = sum(len(e) for e in first.episodes)
    figures = {"episodes": len(first.episodes), "rows": rows, "files": first.files,
               "pickles_s": pickles_s, "store_s": store_s, "speedup": pickles_s / store_s}
    print(f"episodes {len(first.episodes)} ({first.files} files, {rows} rows)")
    print(f"from published pickles: {pickles_s:.3f} s (best of {args.repeats})")
    print(f"from own store:         {store_s:.3f} s (best of {args.repeats})")
    print(f"store is {pickles_s / store_s:.1f}x faster")
    return figures


if __name__ == "__main__":
    main()
