r"""Export every estimate of an estimate npz to TUM and to MCAP, and print the time of each.

Make the estimate first, e.g. for the shared cyl30 (about 70k rows):

    hapticpose estimate --models MODELS \
        --data ../shared/data/haptic_pose_estimation/rollout_plans/cyl30 \
        --estimator observation --out /tmp/cyl30_obs.npz
    python benchmarks/export.py /tmp/cyl30_obs.npz

Target (issue 17): both formats ≤ 30 s for the shared cyl30. The MCAP time includes reading the
source episodes (the features come from them).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from hapticpose.export import ExportConfig, export


def main(argv: list[str] | None = None) -> int:
    """Time ``hapticpose export`` in both formats on ``EST.npz``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("estimate", metavar="EST.npz")
    ap.add_argument("--formats", default="tum,mcap")
    a = ap.parse_args(argv)
    for fmt in a.formats.split(","):
        with tempfile.TemporaryDirectory(prefix=f"export_{fmt}_") as out:
            t0 = time.perf_counter()
            info = export(ExportConfig(a.estimate, fmt, out))
            wall = time.perf_counter() - t0
            size = sum(Path(f).stat().st_size for f in info["files"])
            print(f"{fmt:4s}: {info['episodes']} episodes, {info['rows']} rows → "
                  f"{len(info['files'])} files, {size / 1e6:.1f} MB in {wall:.2f} s "
                  f"({1e6 * wall / info['rows']:.1f} µs/row)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
