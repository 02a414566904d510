"""The ``hapticpose`` command: parse arguments, build a config, call the library.

Each command group lives in ``hapticpose/_cli/<group>.py`` and exposes ``register(subparsers)``;
this module only assembles them and turns hapticpose's own errors into one-line messages.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
from collections.abc import Iterator, Sequence
from typing import Any

from hapticpose import __version__
from hapticpose.errors import HapticposeError, printable

#: Command-group modules under ``hapticpose._cli``, in help order.
COMMAND_MODULES = ("data", "models", "model_sets", "estimators", "sim", "control", "hardware",
                   "export", "demo")


class UsageError(HapticposeError):
    """A command line argparse refuses (unknown option, missing or out-of-range value)."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad command line is one line (`UsageError`), not usage + message."""

    def error(self, message: str) -> None:  # noqa: D102
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (sub-parsers inherit its class, so every level is one-line)."""
    parser = _Parser(
        prog="hapticpose",
        description="Haptic-only object pose estimation and control for underactuated hands.")
    parser.add_argument("--version", action="version", version=f"hapticpose {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"hapticpose._cli.{name}").register(sub)
    return parser


class Terminated(BaseException):
    """SIGTERM (or SIGHUP) arrived: unwinds like Ctrl-C so temporary files and folders go.

    Attributes:
        signum: the signal number (the exit status is 128 + signum).
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: how long after a swallowed SIGTERM/SIGHUP it is sent again, seconds (`_terminate_unwinds`)
RESEND_DELAY_S = 0.01


@contextlib.contextmanager
def _terminate_unwinds() -> Iterator[None]:
    """Turn SIGTERM and SIGHUP into `Terminated` (main thread only) for a command's duration.

    Python's default SIGTERM ends the process without running ``finally`` blocks, which would
    leave atomic writes' temporary files and the emulators' temporary folders behind.

    A signal that lands inside a finaliser or a weakref callback (matplotlib runs them while it
    draws) raises there, where Python only reports the exception and carries on. Such a
    swallowed `Terminated` is sent again from another thread, so it lands once the callback has
    returned; a command that ends before it does is ended with `Terminated` all the same.
    """
    import os
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pid = os.getpid()

    def raise_terminated(signum: int, frame: object) -> None:
        if os.getpid() != pid:  # a forked worker: die the default way, as it would have
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise Terminated(signum)

    previous_hook = sys.unraisablehook
    resends: list[tuple[threading.Timer, int]] = []

    def resend_swallowed(unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, Terminated) and os.getpid() == pid:
            # later and from another thread: sent now, it would land in this hook and be lost
            signum = unraisable.exc_value.signum
            timer = threading.Timer(RESEND_DELAY_S, os.kill, (pid, signum))
            resends.append((timer, signum))
            timer.start()
            return
        previous_hook(unraisable)

    signums = [signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    # A signal the caller ignores (nohup) stays ignored.
    previous = {s: signal.signal(s, raise_terminated) for s in signums
                if signal.getsignal(s) is not signal.SIG_IGN}
    sys.unraisablehook = resend_swallowed
    try:
        yield
        if resends:     # the command ended before a swallowed signal came back: it still counts
            raise Terminated(resends[0][1])
    finally:
        for timer, _ in resends:    # none may fire once the previous handlers are back
            timer.cancel()
        sys.unraisablehook = previous_hook
        for s, handler in previous.items():
            signal.signal(s, handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(f"hapticpose: error: {printable(exc)}", file=sys.stderr)
        return 2
    try:
        with _terminate_unwinds():
            status = args.func(args)
    except HapticposeError as exc:  # one line, even when a path or a parser's message has "\n"
        print(f"hapticpose: error: {printable(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hapticpose: interrupted", file=sys.stderr)
        return 130
    except Terminated as exc:
        print(f"hapticpose: terminated ({signal.Signals(exc.signum).name})", file=sys.stderr)
        return 128 + exc.signum
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
