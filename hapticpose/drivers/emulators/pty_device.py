"""A device emulator on a pseudo-terminal: one thread, a stable path, disconnect and reconnect."""

from __future__ import annotations

import abc
import contextlib
import os
import select
import tempfile
import threading
import time
import tty
from pathlib import Path

from hapticpose.drivers.threads import start_daemon, stop_daemon


class PtyDevice(abc.ABC):
    """Runs ``on_bytes``/``on_tick`` in a thread against the master side of a pty.

    The emulator keeps its own slave fd open: without one, reads on the master raise EIO while
    the client has the port closed. `path` is a symlink (like ``/dev/serial/by-id/...``) that
    `reconnect` repoints to a fresh pty, so a client can reopen the same path after a
    "cable pull" (`disconnect`).

    Args:
        link_dir: directory for the stable symlink (a fresh temp dir by default).
        name: file name of the symlink.
        tick_s: how often `on_tick` runs (streaming devices), seconds.
    """

    def __init__(self, *, link_dir: str | Path | None = None, name: str = "tty",
                 tick_s: float | None = None):
        self._own_dir = link_dir is None
        self.link_dir = Path(link_dir or tempfile.mkdtemp(prefix="hapticpose-emu-"))
        self.link_dir.mkdir(parents=True, exist_ok=True)
        self.path = str(self.link_dir / name)
        self.tick_s = tick_s
        self._master = -1
        self._slave = -1
        self._fd_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.connected = False
        self._open_pty()

    # ------------------------------------------------------------------ pty
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        os.set_blocking(master, False)
        tmp = f"{self.path}.{os.getpid()}.tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        with self._fd_lock:
            self._master, self._slave = master, slave
            self.connected = True

    @property
    def device_path(self) -> str:
        """The current pty slave (``/dev/pts/N``); changes on `reconnect`."""
        return os.path.realpath(self.path)

    def disconnect(self) -> None:
        """Pull the cable: close the pty; the client's next read or write fails."""
        with self._fd_lock:
            for fd in (self._master, self._slave):
                if fd >= 0:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = -1
            self.connected = False

    def reconnect(self) -> None:
        """Plug the cable back in: a fresh pty behind the same `path`."""
        self.disconnect()
        self._open_pty()
        self.on_reconnect()

    def write(self, data: bytes) -> None:
        """Send bytes to the client (dropped while disconnected)."""
        with self._fd_lock:
            fd = self._master
            if fd < 0:
                return
            view = memoryview(data)
            deadline = time.monotonic() + 1.0
            while view and time.monotonic() < deadline:
                try:
                    n = os.write(fd, view)
                    view = view[n:]
                except BlockingIOError:
                    time.sleep(0.0005)
                except OSError:
                    return

    # ------------------------------------------------------------------ thread
    def start(self) -> PtyDevice:
        """Start the emulator thread; returns self."""
        self._thread = start_daemon(self._thread, self._run, type(self).__name__)
        return self

    def stop(self) -> None:
        """Stop the thread, close the pty and remove the symlink (safe to call twice)."""
        stop_daemon(self._stop, self._thread)
        self._thread = None
        self.disconnect()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        if self._own_dir:
            with contextlib.suppress(OSError):
                self.link_dir.rmdir()

    def __enter__(self) -> PtyDevice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            fd = self._master
            if fd < 0:
                time.sleep(0.005)
                continue
            wait = 0.05
            if self.tick_s is not None:
                wait = max(0.0, min(wait, next_tick - time.monotonic()))
            try:
                ready, _, _ = select.select([fd], [], [], wait)
            except (OSError, ValueError):
                continue
            if ready:
                try:
                    data = os.read(fd, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    data = b""
                if data:
                    self.on_bytes(data)
            if self.tick_s is not None and time.monotonic() >= next_tick:
                next_tick += self.tick_s
                if next_tick < time.monotonic() - 10 * self.tick_s:
                    next_tick = time.monotonic()
                self.on_tick()

    @abc.abstractmethod
    def on_bytes(self, data: bytes) -> None:
        """Bytes the client sent."""

    def on_tick(self) -> None:  # noqa: B027 - optional hook
        """Called every ``tick_s`` seconds (streaming devices)."""

    def on_reconnect(self) -> None:  # noqa: B027 - optional hook
        """Called after `reconnect` (a real device reboots when plugged in)."""
