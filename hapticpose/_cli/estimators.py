"""``hapticpose smooth LOG --models DIR [--out FILE]``: smooth one logged episode."""

from __future__ import annotations

import argparse

from hapticpose._cli.common import stderr_console, write_json


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``smooth`` command."""
    p = sub.add_parser("smooth", help="smooth one logged episode (batch factor-graph smoother)")
    p.add_argument("log", metavar="LOG", help="episode file: published pickle or store .npz")
    p.add_argument("--models", required=True, metavar="DIR", help="trained model directory")
    p.add_argument("--out", default=None, metavar="FILE.npz",
                   help="output (default: <LOG stem>.smoothed.npz here); arrays time (T,), "
                        "mean (T, 3) [x_mm, y_mm, θ_rad], cov (T, 3, 3)")
    p.add_argument("--glance", action="store_true",
                   help="use the logged true pose of row 0 as the initial glance")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the summary as JSON")
    p.set_defaults(func=_smooth)


def _smooth(a: argparse.Namespace) -> int:
    from pathlib import Path

    from hapticpose.data import check_outputs
    from hapticpose.estimation.smoothers.batch import SmoothFileConfig, smooth_file

    out = a.out or Path.cwd() / f"{Path(a.log).stem}.smoothed.npz"
    check_outputs([("--out", out, "file"), ("--json", a.json, "file")], inputs=[a.log],
                  models=[a.models])
    summary = smooth_file(SmoothFileConfig(log=a.log, models=a.models, out=a.out,
                                           glance=a.glance))
    err = stderr_console()
    line = (f"smoothed {summary['rows']} rows in {summary['wall_s']:.2f} s → {summary['out']}")
    m = summary.get("metrics")
    if m:
        line += (f"  (vs logged pose: {m['position_rmse_mm']:.2f} mm, "
                 f"{m['orientation_rmse_deg']:.2f}°, NEES {m['nees']:.2f}, "
                 f"coverage95 {m['coverage95']:.2f})")
    err.print(line, highlight=False)
    if a.json:
        write_json(summary, a.json)
    return 0
