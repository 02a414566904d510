"""The ``hapticpose`` command: parse arguments, build a config, call the library.

Each command group lives in ``hapticpose/_cli/<group>.py`` and exposes ``register(subparsers)``;
this module only assembles them and turns hapticpose's own errors into one-line messages.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from hapticpose import __version__
from hapticpose.errors import HapticposeError

#: Command-group modules under ``hapticpose._cli``, in help order.
COMMAND_MODULES = ("data", "models", "estimators", "sim", "control", "hardware", "export",
                   "demo")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser."""
    parser = argparse.ArgumentParser(
        prog="hapticpose",
        description="Haptic-only object pose estimation and control for underactuated hands.")
    parser.add_argument("--version", action="version", version=f"hapticpose {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"hapticpose._cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except HapticposeError as exc:
        print(f"hapticpose: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hapticpose: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
