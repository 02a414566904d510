"""Placeholder for command groups whose library part has not landed yet.

A placeholder says plainly that the command is not built and exits non-zero; it never pretends.
"""

from __future__ import annotations

import argparse
import sys


def add_unbuilt(sub: argparse._SubParsersAction, name: str, help_text: str, issue: str) -> None:
    """Register ``name`` as a command that reports it is not built yet (exit status 3)."""
    p = sub.add_parser(name, help=f"{help_text} [not built yet]")
    p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    def run(_args: argparse.Namespace) -> int:
        print(f"hapticpose {name}: not built yet ({issue})", file=sys.stderr)
        return 3

    p.set_defaults(func=run)
