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


class OutputWriteError(HapticposeError, OSError):
    """An output could not be written (disk full, read-only file system, I/O error).

    Raised by the atomic writers with the path and the system's reason; the temporary file is
    removed first, so the output is left as it was (absent, or the previous complete file).

    Attributes:
        path: the output that could not be written.
        reason: the system's reason (``No space left on device``).
    """

    def __init__(self, path: object, reason: object):
        self.path = str(path)
        self.reason = str(reason)
        super().__init__(f"{path}: cannot write ({reason})")
