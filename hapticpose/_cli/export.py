"""``hapticpose export EST.npz --format tum|mcap --out DIR`` (docs/interop.md)."""

from __future__ import annotations

import argparse

from hapticpose._cli.common import stderr_console


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``export`` command."""
    from hapticpose.export import DEFAULT_SERVO, FORMATS

    p = sub.add_parser("export", help="estimates as TUM trajectories (evo) or MCAP (Foxglove)")
    p.add_argument("estimate", metavar="EST.npz", help="an estimate or smooth npz")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--servo", default=DEFAULT_SERVO, metavar="MODEL",
                   help="Dynamixel model whose resolution turns normalised actuator positions "
                        f"into radians in the MCAP joint states (default {DEFAULT_SERVO})")
    p.add_argument("--overwrite", action="store_true",
                   help="replace files of the same names from an earlier export")
    p.set_defaults(func=_export)


def _export(a: argparse.Namespace) -> int:
    from hapticpose.export import ExportConfig, export

    info = export(ExportConfig(estimate=a.estimate, format=a.format, out=a.out, servo=a.servo,
                               overwrite=a.overwrite))
    stderr_console().print(f"{info['episodes']} episodes, {info['rows']} rows → "
                           f"{len(info['files'])} {a.format} files in {info['out']}",
                           highlight=False)
    return 0
