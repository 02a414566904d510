"""Error types of the data layer."""

from __future__ import annotations

from hapticpose.errors import HapticposeError


class DatasetError(HapticposeError, ValueError):
    """A file or array that cannot be turned into a valid episode.

    The message always names the file and, where it applies, the row, so a one-line report is
    enough to find the problem.
    """

    def __init__(self, message: str, *, path: str | None = None, row: int | None = None):
        self.path = path
        self.row = row
        self.reason = message
        where = ""
        if path:
            where = f"{path}"
            if row is not None:
                where += f", row {row}"
            where += ": "
        super().__init__(where + message)


class UnsafePickleError(DatasetError):
    """A pickle asked for a global outside the allow-list; its payload was never run."""


class OutputPathError(HapticposeError, ValueError):
    """An output path a command cannot or must not write (checked before the work starts)."""
