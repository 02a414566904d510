"""``hapticpose models upgrade DIR --out DIR2``: convert a model set to the current format."""

from __future__ import annotations

import argparse

from hapticpose._cli.common import stderr_console


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``models`` command group."""
    p = sub.add_parser("models", help="model-set maintenance (format upgrades)")
    group = p.add_subparsers(dest="models_command", required=True)
    u = group.add_parser("upgrade", help="convert a model set of an older format to the "
                                         "current one (DIR is never modified)")
    u.add_argument("dir", metavar="DIR", help="the model set to convert")
    u.add_argument("--out", required=True, metavar="DIR2", help="the converted set's folder")
    u.add_argument("--calibrate-data", nargs="+", default=None, metavar="PATH",
                   help="also fit the estimators' calibration on these labelled episodes")
    u.add_argument("--envelope-data", nargs="+", default=None, metavar="PATH",
                   help="also fit the training envelope (for gating bad samples) on the set's "
                        "own training episodes, found below these paths by content hash")
    u.add_argument("--stream-data", nargs="+", default=None, metavar="PATH",
                   help="also fit the stream Γ (reach's default Γ) on the set's own train and "
                        "validation episodes, found below these paths by content hash")
    u.set_defaults(func=_upgrade)


def _upgrade(a: argparse.Namespace) -> int:
    from hapticpose.estimation.upgrade import upgrade

    info = upgrade(a.dir, a.out, a.calibrate_data, a.envelope_data, a.stream_data)
    stream = info["stream_observation"]
    changed = info["calibrated"] or info["envelope_rows"] or stream
    what = (f"version {info['from_version']} → {info['to_version']}"
            if info["from_version"] != info["to_version"]
            else "already the current version" + ("" if changed else ": verified copy"))
    stderr_console().print(f"{a.dir} → {info['out']} ({what}"
                           + (", calibrated" if info["calibrated"] else "")
                           + (f", envelope of {info['envelope_rows']} training rows"
                              if info["envelope_rows"] else "")
                           + (f", stream Γ {stream['position_rmse_mm']:.2f} mm on validation"
                              if stream else "")
                           + f"); sha256 {info['sha256'][:16]}", highlight=False, soft_wrap=True)
    for name, why in info["dropped"].items():
        keep = (" (--envelope-data PATH fitted a new one)" if info["envelope_rows"]
                else "; fit one with --envelope-data PATH")
        stderr_console().print(f"hapticpose: note: {a.dir}/{name} left out: {why}{keep}",
                               highlight=False, soft_wrap=True)
    return 0
