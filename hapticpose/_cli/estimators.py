"""``hapticpose smooth LOG... --models DIR [--out FILE|DIR]``: smooth logged episodes."""

from __future__ import annotations

import argparse
from pathlib import Path

from hapticpose._cli.common import CliError, print_session_offset, stderr_console, write_json
from hapticpose._cli.parallel_args import add_parallel_arguments, parallel_config, start_workers
from hapticpose.parallel import task_error_line


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``smooth`` command."""
    p = sub.add_parser("smooth", help="smooth logged episodes (batch factor-graph smoother)")
    p.add_argument("log", metavar="LOG", nargs="+",
                   help="episode file (published pickle or store .npz), or several, or folders")
    p.add_argument("--models", required=True, metavar="DIR", help="trained model directory")
    p.add_argument("--out", default=None, metavar="FILE.npz|DIR",
                   help="one file: the output (default: <LOG stem>.smoothed.npz here); several "
                        "logs or a folder: the output directory (required), one "
                        "<stem>.smoothed.npz per episode at its place below the folder given. "
                        "Arrays time (T,), mean (T, 3) [x_mm, y_mm, θ_rad], cov (T, 3, 3)")
    p.add_argument("--glance", action="store_true",
                   help="use the logged true pose of row 0 as the initial glance")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the summary as JSON")
    p.add_argument("--align-session", action="store_true", dest="align_session",
                   help="several logs or a folder: they are one new recording session of the "
                        "set's object; shift their FlX readings onto the set's training "
                        "baseline first (features only; not for another object)")
    p.add_argument("--skip-bad", action="store_true", dest="skip_bad",
                   help="several logs: list and skip an episode that fails instead of "
                        "stopping the run")
    add_parallel_arguments(p)
    p.set_defaults(func=_smooth)


def _is_many(a: argparse.Namespace) -> bool:
    return len(a.log) > 1 or Path(a.log[0]).is_dir()


def _smooth(a: argparse.Namespace) -> int:
    if _is_many(a):
        return _smooth_many(a)
    if a.align_session:
        raise CliError("--align-session takes the offset from a whole session: give all of its "
                       "logs (several LOG arguments or a folder), not one")
    from hapticpose.data import check_outputs
    from hapticpose.estimation.smoothers.batch import SmoothFileConfig, smooth_file

    out = a.out or Path.cwd() / f"{Path(a.log[0]).stem}.smoothed.npz"
    check_outputs([("--out", out, "file"), ("--json", a.json, "file")], inputs=[a.log[0]],
                  models=[a.models])
    summary = smooth_file(SmoothFileConfig(log=a.log[0], models=a.models, out=a.out,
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


def _smooth_many(a: argparse.Namespace) -> int:
    start_workers(a, ["hapticpose.estimation.smooth_many"], estimators=["smoother"])
    from hapticpose.estimation.smooth_many import SmoothManyConfig, smooth_files

    if not a.out:
        raise CliError("--out DIR is required when smoothing several logs or a folder")
    summary = smooth_files(SmoothManyConfig(logs=tuple(a.log), models=a.models, out=a.out,
                                            glance=a.glance, align_session=a.align_session,
                                            parallel=parallel_config(a)))
    err = stderr_console()
    print_session_offset(summary)
    for s in summary["skipped"]:
        err.print(f"skipped {task_error_line(s['episode'], s['error'])}", highlight=False,
                  markup=False, soft_wrap=True)
    err.print(f"smoothed {summary['episodes']} episodes, {summary['rows']} rows in "
              f"{summary['wall_s']:.1f} s → {summary['out']}"
              + (f" ({summary['bad_files']} bad files)" if summary["bad_files"] else ""),
              highlight=False)
    if a.json:
        write_json(summary, a.json)
    return 1 if summary["bad_files"] or summary["skipped"] else 0
