"""docs/cli.md, the command reference, names every sub-command and every long option."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from hapticpose.cli import build_parser

REFERENCE = Path(__file__).resolve().parents[2] / "docs" / "cli.md"


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
              ) -> dict[tuple[str, ...], list[str]]:
    """{sub-command path: its documented long options} (hidden aliases left out)."""
    out: dict[tuple[str, ...], list[str]] = {}
    options = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out |= _commands(sub, path + (name,))
        elif action.help != argparse.SUPPRESS:
            options += [o for o in action.option_strings if o.startswith("--") and o != "--help"]
    out[path] = options
    return out


def test_the_reference_names_every_command_and_option():
    text = REFERENCE.read_text()
    missing = []
    for path, options in _commands(build_parser()).items():
        if path and not re.search(r"hapticpose " + re.escape(" ".join(path)) + r"\b", text):
            missing.append(" ".join(path))
        missing += [f"{' '.join(path) or 'hapticpose'} {o}" for o in options
                    if not re.search(re.escape(o) + r"(?![a-z-])", text)]
    assert not missing, f"docs/cli.md does not mention: {', '.join(missing)}"
