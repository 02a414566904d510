"""Which local worker died first, and the one-line message that names its episode.

When one loky worker dies, the executor kills the others too, so only the first death points at
the task to blame. `DeathWatch` follows the workers running tasks through marker files (task
index → worker pid, written by `hapticpose.parallel`'s worker wrapper) and notes who exits first.
"""

from __future__ import annotations

import os
import select
from collections.abc import Sequence
from pathlib import Path
from typing import Any


class DeathWatch:
    """Watches the workers running tasks (markers: index → worker pid); notes who died first.

    When one local worker dies the executor kills the others too, so only the first death is
    the task to blame. The watch blocks on a pidfd per worker (Linux), so it wakes on the first
    exit itself rather than on a timer that could see the executor's kills in the same tick;
    without pidfds it falls back to polling.
    """

    def __init__(self, markers: Path, period_s: float = 0.05):
        import threading

        self.markers, self.period_s = markers, period_s
        self.order: list[list[int]] = []
        self._seen: set[int] = set()
        self._fds: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> DeathWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def _running(self) -> list[tuple[int, int]]:
        out = []
        for f in self.markers.iterdir():
            try:
                out.append((int(f.name), int(f.read_text() or -1)))
            except (OSError, ValueError):
                continue
        return out

    def _note(self, dead_pids: set[int], running: list[tuple[int, int]]) -> None:
        dead = [i for i, pid in running if pid in dead_pids and i not in self._seen]
        if dead:
            self.order.append(sorted(dead))
            self._seen.update(dead)

    def _poll(self) -> None:
        running = self._running()
        self._note({pid for _, pid in running if not _alive(pid)}, running)

    def _wait_pidfds(self, poller: Any) -> None:
        """One wait on the workers' pidfds; notes the workers whose exit woke it."""
        running = self._running()
        gone: set[int] = set()
        for pid in {pid for _, pid in running} - set(self._fds):
            try:
                fd = os.pidfd_open(pid)
            except ProcessLookupError:
                gone.add(pid)
                continue
            self._fds[pid] = fd
            poller.register(fd, select.POLLIN)
        if gone:
            self._note(gone, running)
        by_fd = {fd: pid for pid, fd in self._fds.items()}
        ready = {by_fd[fd] for fd, _ in poller.poll(self.period_s * 1000) if fd in by_fd}
        if ready:
            self._note(ready, self._running())
            for pid in ready:
                poller.unregister(self._fds[pid])
                os.close(self._fds.pop(pid))

    def _run(self) -> None:
        if not hasattr(os, "pidfd_open"):
            while not self._stop.wait(self.period_s):
                self._poll()
            return
        poller = select.poll()
        while not self._stop.is_set():
            try:
                self._wait_pidfds(poller)
            except OSError:  # pidfds unsupported by this kernel: poll on a timer
                while not self._stop.wait(self.period_s):
                    self._poll()
                return

    def first_dead(self) -> list[int]:
        """Indices of the tasks whose worker died first (all still running if none seen)."""
        self._stop.set()
        self._thread.join()
        self._poll()
        if self.order:
            return self.order[0]
        return sorted(i for i, _ in self._running())



def died_message(indices: list[int], names: Sequence[str], exc: BaseException) -> str:
    import re

    codes = re.search(r"exit codes of the workers are (\{[^}]*\})", " ".join(str(exc).split()))
    what = ", ".join(names[i] for i in indices) or "an unknown task"
    return (f"a local worker process died while running {what}"
            + (f" (exit code {codes.group(1)})" if codes else "") + "; rerun that episode "
            "alone to see why (out of memory, a crash in native code, or killed)")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (OSError, ValueError):
        return False
    try:  # a zombie still answers kill(0)
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except (OSError, IndexError):
        return True
