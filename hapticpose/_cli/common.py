"""Helpers shared by the command modules: console, JSON output, errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from hapticpose.errors import HapticposeError


class CliError(HapticposeError):
    """A command-line usage problem (bad combination of options, missing prerequisite)."""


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


def write_json(obj: Any, path: str | None) -> None:
    """Write ``obj`` as JSON to ``path`` (``-`` or ``None`` → stdout)."""
    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default)
    if path in (None, "-"):
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    else:
        from hapticpose.data.store import atomic_write_bytes

        atomic_write_bytes(Path(path), (text + "\n").encode())


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
