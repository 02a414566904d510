"""An online estimator in a child process, so that its update overlaps the controller's rollout.

One MPC step is [estimator update] → [sample, linearise Γ, roll out m × H] → [score with the
belief]. The rollout does not need the belief (it enters only the cost), so with the estimator on
the machine's second core the step takes max(update, rollout) + score instead of their sum:
`run_reach` submits the new sample here, lets the controller `prepare` its rollout, then collects
the belief (`benchmarks/mpc.py` measures the saving).

The child builds the estimator from the model directory (`ModelSet.load` + `make_estimator`, the
same seed), so it gives the same numbers as the estimator in-process; messages are small tuples of
arrays over a `multiprocessing` pipe. A child that fails or dies raises
`EstimatorProcessError` in the parent with the child's exception or exit code (its whole
traceback in ``child_traceback``); nothing hangs.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.errors import HapticposeError
from hapticpose.estimation.base import Filter
from hapticpose.estimation.online import estimate_by_steps
from hapticpose.estimation.trajectory import Trajectory


class EstimatorProcessError(HapticposeError):
    """The estimator's child process failed to start, raised, or died.

    The message is one line (the child's exception, for a failure in the child);
    ``child_traceback`` holds the child's whole traceback, or None.
    """

    def __init__(self, message: str, child_traceback: str | None = None):
        super().__init__(message)
        self.child_traceback = child_traceback


def _last_exception_line(formatted: str) -> str:
    """``"ValueError: ..."`` from a `traceback.format_exc` text (its last non-empty line)."""
    lines = [line.strip() for line in formatted.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "unknown error"


def _serve(conn: Any, models_dir: str, name: str, seed: int, options: dict,
           threads: int) -> None:
    """Child main loop: build the estimator, then answer ``reset`` / ``step`` until ``stop``."""
    try:
        import torch

        torch.set_num_threads(threads)
        from hapticpose.estimation.models import ModelSet
        from hapticpose.estimation.registry import make_estimator

        estimator = make_estimator(name, ModelSet.load(Path(models_dir)), seed=seed, **options)
    except BaseException:  # noqa: BLE001 - every start failure goes back to the parent
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ok", None))
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):     # the parent is gone
            return
        kind = message[0]
        if kind == "stop":
            return
        try:
            if kind == "reset":
                estimator.reset(glance=message[1])
                reply = None
            elif kind == "step":
                features, action, time_s = message[1:]
                reply = estimator.step(features, action, time_s)
            else:
                raise ValueError(f"unknown message {kind!r}")
        except BaseException:  # noqa: BLE001 - reported to the parent, which raises
            conn.send(("error", traceback.format_exc()))
            continue
        conn.send(("ok", reply))


class EstimatorProcess(Filter):
    """A registered online estimator (``pf``, ``ukf``, ``fixed-lag``) run in a child process.

    ``step`` = ``submit`` + ``collect``; between the two the caller is free to work (the
    controller's `prepare`). Use as a context manager or call `close`.

    Args:
        models_dir: a trained model directory (``hapticpose train --out``).
        name: estimator name (`hapticpose.estimation.registry.ESTIMATORS`).
        seed: the estimator's seed (same seed, same estimates as in-process).
        options: extra ``make_estimator`` options.
        threads: torch threads in the child.
        timeout_s: longest wait for a reply before the child counts as hung.
    """

    causal = True

    def __init__(self, models_dir: Path | str, name: str = "pf", *, seed: int = 0,
                 options: dict | None = None, threads: int = 1, timeout_s: float = 60.0):
        self.name = name
        self.timeout_s = float(timeout_s)
        # spawn, not fork: a forked torch (OpenMP pools, oneDNN state) is not safe to use
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_serve, args=(child, str(models_dir), name, int(seed), dict(options or {}),
                                 int(threads)), daemon=True, name=f"hapticpose-{name}")
        self._process.start()
        child.close()
        self._pending = False
        self._closed = False
        self._reply("start")

    def _reply(self, what: str) -> Any:
        """Wait for the child's answer to ``what``; raise on an error, a death or a hang."""
        try:
            ready = self._conn.poll(self.timeout_s)
            if ready:
                status, payload = self._conn.recv()
        except (EOFError, OSError):
            ready, status, payload = True, "died", None
        if not ready:
            self.close()
            raise EstimatorProcessError(f"estimator process gave no answer to {what} within "
                                        f"{self.timeout_s:.0f} s")
        if status == "ok":
            return payload
        if status == "died":
            self._process.join(1.0)
            code = self._process.exitcode
            self._closed = True
            raise EstimatorProcessError(f"estimator process died during {what} "
                                        f"(exit code {code})")
        raise EstimatorProcessError(f"estimator process failed during {what}: "
                                    f"{_last_exception_line(str(payload))}",
                                    child_traceback=str(payload))

    def _send(self, message: tuple) -> None:
        if self._closed:
            raise EstimatorProcessError("estimator process is closed")
        try:
            self._conn.send(message)
        except (BrokenPipeError, OSError) as exc:
            self._closed = True
            raise EstimatorProcessError(f"estimator process is gone "
                                        f"(exit code {self._process.exitcode})") from exc

    def reset(self, glance: np.ndarray | None = None) -> None:
        """Start an episode (see `Filter.reset`); drops an uncollected update."""
        if self._pending:
            self.collect()
        self._send(("reset", None if glance is None else np.asarray(glance, np.float64)))
        self._reply("reset")

    def submit(self, features: np.ndarray, action: np.ndarray | None,
               time_s: float | None = None) -> None:
        """Start fusing one sample: (6,) features, (2,) action (``None`` first); returns at once."""
        if self._pending:
            raise EstimatorProcessError("collect() the previous update before submitting another")
        f = np.asarray(features, dtype=np.float64)
        if f.shape != (6,):
            raise ValueError(f"features must have shape (6,), got {f.shape}")
        a = None if action is None else np.asarray(action, dtype=np.float64).reshape(2)
        self._send(("step", f, a, None if time_s is None else float(time_s)))
        self._pending = True

    def collect(self) -> tuple[np.ndarray, np.ndarray]:
        """The submitted update's ``(mean (3,), cov (3, 3))``; waits for it."""
        if not self._pending:
            raise EstimatorProcessError("nothing submitted")
        self._pending = False
        mean, cov = self._reply("step")
        return np.asarray(mean), np.asarray(cov)

    def step(self, features: np.ndarray, action: np.ndarray | None,
             time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """See `Filter.step` (submit, then wait)."""
        self.submit(features, action, time_s)
        return self.collect()

    def estimate(self, episode: Episode, glance: np.ndarray | None = None) -> Trajectory:
        """Step through a logged episode (as a control loop would)."""
        return estimate_by_steps(self, episode, glance)

    def close(self) -> None:
        """Stop the child (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.send(("stop",))
        except (BrokenPipeError, OSError):
            pass
        self._process.join(5.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(1.0)
        self._conn.close()

    def __enter__(self) -> EstimatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
