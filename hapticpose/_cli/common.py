"""Helpers shared by the command modules: console, JSON output, errors."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hapticpose.errors import HapticposeError


class CliError(HapticposeError):
    """A command-line usage problem (bad combination of options, missing prerequisite)."""


def int_range(lo: int, hi: int | None = None):  # noqa: ANN201 - an argparse type function
    """An argparse ``type`` for an integer in ``[lo, hi]`` (``hi`` None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            want = f"between {lo} and {hi}" if hi is not None else f"at least {lo}"
            raise argparse.ArgumentTypeError(f"must be {want}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


def float_range(lo: float | None = None, hi: float | None = None, *,  # noqa: ANN201
                open_lo: bool = False):
    """An argparse ``type`` for a finite float ≥ ``lo`` (> ``lo`` with ``open_lo``), ≤ ``hi``.

    ``None``: no bound on that side.
    """
    import math

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        bad_lo = lo is not None and (value <= lo if open_lo else value < lo)
        if not math.isfinite(value) or bad_lo or (hi is not None and value > hi):
            bounds = ([f"{'>' if open_lo else '≥'} {lo:g}"] if lo is not None else []) + \
                ([f"≤ {hi:g}"] if hi is not None else [])
            want = " " + " and ".join(bounds) if bounds else ""
            raise argparse.ArgumentTypeError(f"must be a finite number{want}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


def name_list(text: str) -> list[str]:
    """An argparse ``type`` for a comma-separated list of at least one name (``pf,smoother``)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected one or more comma-separated names, got "
                                         f"{text!r}")
    return names


name_list.__name__ = "names"


#: Any finite number (a coordinate, an angle).
FINITE = float_range()
#: Seeds: what numpy's SeedSequence and torch's manual_seed both take.
SEED = int_range(0, 2**32 - 1)
#: Counts that may be zero (0 usually meaning "the default").
COUNT0 = int_range(0)
#: Counts of at least one.
COUNT1 = int_range(1)

SKIP_BAD_HELP = ("go on without bad input files (each is listed with its reason); by default a "
                 "bad file is an error")


def print_skipped(errors) -> None:  # noqa: ANN001 - DatasetErrors of a skip_bad load
    """List every input file a ``--skip-bad`` load left out, with its reason, on stderr."""
    if not errors:
        return
    err = stderr_console()
    for e in errors:
        err.print(f"[yellow]skipped bad file:[/yellow] {e}", highlight=False, soft_wrap=True)
    err.print(f"{len(errors)} bad file{'s' if len(errors) > 1 else ''} skipped", highlight=False)


def stderr_console():  # noqa: ANN201
    """A rich console on stderr (progress and tables never pollute --json on stdout)."""
    from rich.console import Console

    return Console(stderr=True)


def stdout_console():  # noqa: ANN201
    """A rich console on stdout.

    Piped to a file or CI log there is no terminal width to respect; rich would assume 80 columns
    and truncate the tables' names, so use 120 unless ``COLUMNS`` says otherwise.
    """
    import os
    import sys

    from rich.console import Console

    width = None if sys.stdout.isatty() or "COLUMNS" in os.environ else 120
    return Console(width=width)


def print_session_offset(report: dict) -> None:
    """The session alignment's shift on stderr, when a report says one was applied."""
    if "session_offset" in report:
        f1, f2 = report["session_offset"][4:6]
        stderr_console().print(f"session alignment: F1 {f1:+.2f}, F2 {f2:+.2f} added to every "
                               f"row", highlight=False)


def write_json(obj: Any, path: str | None) -> None:
    """Write ``obj`` as JSON to ``path`` (``-`` or ``None`` → stdout), atomically to a file."""
    if path in (None, "-"):
        from hapticpose.data.store import json_default

        text = json.dumps(obj, indent=2, sort_keys=False, default=json_default)
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    else:
        from hapticpose.data.store import atomic_write_json

        atomic_write_json(Path(path), obj, sort_keys=False)
