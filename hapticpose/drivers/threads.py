"""The drivers' background threads: daemon threads stopped by an event and joined."""

from __future__ import annotations

import threading
from collections.abc import Callable


def start_daemon(thread: threading.Thread | None, target: Callable[[], None], name: str
                 ) -> threading.Thread:
    """``thread`` when it is already running, else a new started daemon thread on ``target``."""
    if thread is not None:
        return thread
    thread = threading.Thread(target=target, name=name, daemon=True)
    thread.start()
    return thread


def stop_daemon(stop: threading.Event, thread: threading.Thread | None,
                timeout_s: float = 2.0) -> None:
    """Ask the thread to stop (``stop.set()``) and wait up to ``timeout_s`` for it."""
    stop.set()
    if thread is not None:
        thread.join(timeout=timeout_s)
