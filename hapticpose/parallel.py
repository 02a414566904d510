"""Run independent tasks in order: in this process, on local worker processes, or on Dask.

One engine for every batch command (``estimate``, ``evaluate``, ``smooth``, ``sim collect``,
the training sweeps). joblib is the front end; ``jobs > 1`` uses its local process backend
(loky), ``scheduler`` its Dask backend on an existing ``distributed`` cluster, and ``jobs == 1``
the plain loop in this process, which is the reference the others reproduce bit for bit.

A task is a small picklable value (paths and configs, never torch or GTSAM objects) and the task
function a module-level function; results come back in task order whatever the backend. Each
task runs with ``threads`` torch/BLAS threads (one by default: two threads on a busy core are
far slower than one, and the same thread count keeps the float results identical). Objects a
worker builds once (a model set) go through `process_cache`.

Local workers are forked from a fork server that imports the task's modules once (torch, GTSAM,
the model code: seconds per process). `prestart` starts it when a command begins, so those
imports run beside the command's own loading of its inputs instead of after it.

joblib, distributed and threadpoolctl are imported lazily: ``import hapticpose`` stays light.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hapticpose._worker_watch import DeathWatch, died_message
from hapticpose.errors import HapticposeError

#: Environment variables that cap OpenMP/BLAS threads in a worker before those libraries load.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
#: How long to wait for the Dask scheduler to answer (s).
CONNECT_TIMEOUT_S = 20.0
#: The most local worker processes (``--jobs``) and threads per task (``--threads-per-job``).
MAX_JOBS = 1024


class ParallelError(HapticposeError):
    """The run cannot be distributed (bad options, unreachable cluster, paths workers lack)."""


class TaskError(ParallelError):
    """A task failed; the message names the task (its episode) and the error."""


class WorkerDiedError(ParallelError):
    """A local worker process died (killed, out of memory, crashed) while running a task."""


@dataclass(frozen=True)
class ParallelConfig:
    """Where and how to run a batch of tasks.

    Attributes:
        jobs: local worker processes (1: the sequential loop in this process).
        scheduler: address of a Dask ``distributed`` scheduler (``tcp://host:8786``); when set,
            ``jobs`` must stay 1 and the cluster's workers run the tasks.
        threads: torch/BLAS threads per task (also applied to the sequential loop, so its
            floats match the workers').
        progress: one progress bar on stderr across all workers.
        skip_bad: a failing task is listed and skipped instead of stopping the run.
    """

    jobs: int = 1
    scheduler: str | None = None
    threads: int = 1
    progress: bool = True
    skip_bad: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) \
                or not 1 <= self.jobs <= MAX_JOBS:
            raise ParallelError(f"--jobs must be an integer between 1 and {MAX_JOBS}, got "
                                f"{self.jobs!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) \
                or not 1 <= self.threads <= MAX_JOBS:
            raise ParallelError(f"threads per worker must be an integer between 1 and "
                                f"{MAX_JOBS}, got {self.threads!r}")
        if self.scheduler is not None and not str(self.scheduler).strip():
            raise ParallelError("--scheduler needs an address such as tcp://host:8786")
        if self.scheduler and self.jobs != 1:
            raise ParallelError("give either --jobs N (local processes) or --scheduler ADDRESS "
                                "(a Dask cluster), not both")

    @property
    def backend(self) -> str:
        """``"sequential"``, ``"loky"`` (local processes) or ``"dask"``."""
        if self.scheduler:
            return "dask"
        return "sequential" if self.jobs == 1 else "loky"


@dataclass(frozen=True)
class Failure:
    """A task that failed under ``skip_bad``: its index, name and one-line error."""

    index: int
    name: str
    error: str


@dataclass
class Outcome:
    """All results in task order (``None`` where a task failed) and the failures.

    ``done``: how many tasks, in task order, have finished (all of them unless a run stopped).
    """

    values: list[Any] = field(default_factory=list)
    failures: list[Failure] = field(default_factory=list)
    done: int = 0


# ----------------------------------------------------------------------------- per process
_CACHE: dict[Any, Any] = {}


def process_cache(key: Any, build: Callable[[], Any]) -> Any:
    """The object cached under ``key`` in this process, built by ``build()`` on first use.

    Workers keep it between tasks (a model set is loaded once per worker); put something that
    changes with the content (a file's mtime) in ``key`` so a long-lived Dask worker does not
    serve a stale object.
    """
    if key not in _CACHE:
        _CACHE[key] = build()
    return _CACHE[key]


def path_stamp(path: str | Path) -> tuple[str, int]:
    """``(absolute path, mtime in ns)``, a cache key that changes when the file is rewritten."""
    p = Path(path).absolute()
    return str(p), p.stat().st_mtime_ns


def _set_torch_threads(threads: int) -> None:
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def _limit_worker_threads(threads: int) -> None:
    """Cap this worker process's threads (env for libraries not loaded yet, then the loaded)."""
    for var in THREAD_ENV:
        os.environ[var] = str(threads)
    from threadpoolctl import threadpool_limits

    threadpool_limits(threads)
    _set_torch_threads(threads)


def _worker_call(fn: Callable[[Any], Any], task: Any, index: int, threads: int,
                 marker_dir: str | None) -> tuple[int, bool, Any]:
    """Run one task in a worker: ``(index, True, value)`` or ``(index, False, error line)``."""
    _limit_worker_threads(threads)
    marker = Path(marker_dir) / str(index) if marker_dir else None
    if marker is not None:
        marker.write_text(str(os.getpid()))
    try:
        value = fn(task)
    except Exception as exc:  # noqa: BLE001 - any task error becomes one line naming the task
        return index, False, error_line(exc)
    finally:
        _set_torch_threads(threads)  # the task may have imported torch
        if marker is not None:
            marker.unlink(missing_ok=True)
    return index, True, value


def error_line(exc: BaseException) -> str:
    """One line for an exception (hapticpose errors as they are, others with their type)."""
    text = " ".join(str(exc).split())
    if isinstance(exc, HapticposeError):
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def missing_paths(paths: Sequence[str]) -> list[str]:
    """The paths of ``paths`` this process cannot stat (run on every worker at the start)."""
    missing = []
    for p in paths:
        try:
            os.stat(p)
        except OSError:
            missing.append(p)
    return missing


@contextmanager
def _sequential_threads(threads: int) -> Iterator[None]:
    """Cap BLAS/torch threads in this process for the sequential loop, restored after."""
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    with threadpool_limits(threads), _thread_env(threads, torch is None):
        try:
            yield
        finally:
            torch = sys.modules.get("torch")
            if torch is not None and before is not None:
                torch.set_num_threads(before)


@contextmanager
def _thread_env(threads: int, enabled: bool = True) -> Iterator[None]:
    """`THREAD_ENV` set to ``threads`` inside (when ``enabled``), as it was after."""
    before = {var: os.environ.get(var) for var in THREAD_ENV}
    if enabled:  # read by a library loaded inside (torch, a fork server), not by loaded ones
        os.environ.update({var: str(threads) for var in THREAD_ENV})
    try:
        yield
    finally:
        for var, value in before.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


# ----------------------------------------------------------------------------- the engine
def prestart(cfg: ParallelConfig, preload: Sequence[str] = ()) -> None:
    """Start the local workers' fork server now, importing the modules ``preload`` in it.

    A command calls this before loading its inputs; the workers are then forked ready (modules
    imported, threads capped) when the tasks start. Nothing happens for the sequential and Dask
    backends, or where the platform has no fork server.

    Args:
        cfg: the run's options (``jobs``, ``threads``).
        preload: importable module names the tasks need (e.g. the task function's module).
    """
    if cfg.backend == "loky":
        _start_fork_server(cfg.threads, preload)


def _start_fork_server(threads: int, preload: Sequence[str]) -> bool:
    """Make loky fork its workers from a fork server importing ``preload``; False if unavailable.

    The server keeps the modules and the environment it started with: the first call decides.
    """
    import multiprocessing
    from multiprocessing import forkserver

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return False
    from joblib.externals.loky.backend.context import set_start_method

    modules = sorted({"joblib.externals.loky.process_executor", *preload})
    multiprocessing.set_forkserver_preload(modules)
    set_start_method("forkserver", force=True)
    with _thread_env(threads):  # the server reads them once, when it starts
        forkserver.ensure_running()
    return True


def imap(fn: Callable[[Any], Any], tasks: Sequence[Any], names: Sequence[str],
         cfg: ParallelConfig, *, label: str = "tasks", paths: Sequence[str] = (),
         failures: list[Failure] | None = None) -> Iterator[tuple[int, Any]]:
    """Run ``fn(task)`` for every task; yield ``(index, result)`` in task order.

    Args:
        fn: a module-level function (workers import it by name).
        tasks: picklable task values.
        names: one name per task (the episode's file), used in every message.
        cfg: backend, threads, progress, skip_bad.
        label: progress-bar text.
        paths: files or folders every worker must see (checked before the first task).
        failures: with ``cfg.skip_bad``, failed tasks are appended here and not yielded.

    Raises:
        TaskError: a task raised (without ``skip_bad``): ``"<name>: <error>"``.
        WorkerDiedError: a local worker process died; names the episode(s) it was running.
        ParallelError: the cluster is unreachable or a worker cannot see ``paths``.
    """
    if len(names) != len(tasks):
        raise ParallelError(f"{len(tasks)} tasks but {len(names)} names")
    paths = [str(Path(p).absolute()) for p in paths]
    missing = missing_paths(paths)
    if missing:
        raise ParallelError(f"{missing[0]}: no such file or directory")
    if failures is None:
        failures = []
    with _progress(cfg.progress and len(tasks) > 1, label, len(tasks)) as advance:
        if cfg.backend == "sequential":
            results = _run_sequential(fn, tasks, cfg.threads)
        elif cfg.backend == "loky":
            results = _run_loky(fn, tasks, names, cfg)
        else:
            results = _run_dask(fn, tasks, cfg, paths)
        yield from _in_order(results, names, cfg.skip_bad, failures, advance)


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], names: Sequence[str],
              cfg: ParallelConfig, *, label: str = "tasks", paths: Sequence[str] = (),
              on_interrupt: Callable[[Outcome], None] | None = None) -> Outcome:
    """`imap` collected: every result in task order (``None`` at skipped failures).

    ``on_interrupt``: called with the outcome so far (``done`` < the task count) when the run
    stops early — Ctrl-C, a signal turned into an exception, or a task's failure — before that
    exception goes on.
    """
    out = Outcome(values=[None] * len(tasks))
    try:
        for i, value in imap(fn, tasks, names, cfg, label=label, paths=paths,
                             failures=out.failures):
            out.values[i] = value
            out.done = i + 1
    except BaseException:
        if on_interrupt is not None:
            out.done = max([out.done] + [f.index + 1 for f in out.failures])
            on_interrupt(out)
        raise
    out.done = len(tasks)
    return out


def _in_order(results: Iterator[tuple[int, bool, Any]], names: Sequence[str], skip_bad: bool,
              failures: list[Failure], advance: Callable[[], None]
              ) -> Iterator[tuple[int, Any]]:
    """Reorder completed results into task order; failures raise or are recorded."""
    pending: dict[int, tuple[bool, Any]] = {}
    nxt = 0
    for index, ok, value in results:
        advance()
        pending[index] = (ok, value)
        while nxt in pending:
            ok, value = pending.pop(nxt)
            if ok:
                yield nxt, value
            elif skip_bad:
                failures.append(Failure(nxt, names[nxt], value))
            else:
                raise TaskError(task_error_line(names[nxt], value))
            nxt += 1


def task_error_line(name: str, error: str) -> str:
    """``"<name>: <error>"``, or the error alone when it already starts with the task's file."""
    file = name.split(" (", 1)[0]
    return error if error.startswith(f"{file}:") else f"{name}: {error}"


def _run_sequential(fn: Callable[[Any], Any], tasks: Sequence[Any], threads: int
                    ) -> Iterator[tuple[int, bool, Any]]:
    with _sequential_threads(threads):
        for i, task in enumerate(tasks):
            try:
                value = fn(task)
            except Exception as exc:  # noqa: BLE001 - same one-line contract as the workers
                yield i, False, error_line(exc)
                continue
            finally:
                _set_torch_threads(threads)
            yield i, True, value


def _run_loky(fn: Callable[[Any], Any], tasks: Sequence[Any], names: Sequence[str],
              cfg: ParallelConfig) -> Iterator[tuple[int, bool, Any]]:
    import tempfile

    from joblib import Parallel, delayed
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    module = getattr(fn, "__module__", None)
    _start_fork_server(cfg.threads, [module] if module and module != "__main__" else [])
    with tempfile.TemporaryDirectory(prefix="hapticpose-jobs-") as markers, \
            DeathWatch(Path(markers)) as watch:
        par = Parallel(n_jobs=cfg.jobs, backend="loky", return_as="generator_unordered",
                       batch_size=1, inner_max_num_threads=cfg.threads)
        gen = par(delayed(_worker_call)(fn, t, i, cfg.threads, markers)
                  for i, t in enumerate(tasks))
        try:
            yield from gen
        except TerminatedWorkerError as exc:
            raise WorkerDiedError(died_message(watch.first_dead(), names, exc)) from None


def _run_dask(fn: Callable[[Any], Any], tasks: Sequence[Any], cfg: ParallelConfig,
              paths: Sequence[str]) -> Iterator[tuple[int, bool, Any]]:
    from joblib import Parallel, delayed, parallel_config

    client = connect(cfg.scheduler)
    try:
        check_workers(client, paths)
        with parallel_config(backend="dask"):
            par = Parallel(return_as="generator_unordered", batch_size=1)
            yield from par(delayed(_worker_call)(fn, t, i, cfg.threads, None)
                           for i, t in enumerate(tasks))
    finally:
        client.close()


def connect(address: str | None) -> Any:
    """A ``distributed.Client`` on the scheduler at ``address`` (one-line error if unreachable)."""
    try:
        from distributed import Client
    except ImportError as exc:
        raise ParallelError(f"--scheduler needs the 'distributed' package ({exc}); install the "
                            f"project's dependencies as in the README") from None
    try:
        return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=True)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ParallelError(f"cannot reach the Dask scheduler at {address}: "
                            f"{error_line(exc)}") from None


def check_workers(client: Any, paths: Sequence[str], wait_s: float = 30.0) -> None:
    """Every worker of ``client`` must see ``paths`` (the same files as this machine)."""
    deadline = time.monotonic() + wait_s
    while not client.scheduler_info().get("workers"):
        if time.monotonic() > deadline:
            raise ParallelError(f"the Dask scheduler at {client.scheduler.address} has no "
                                f"workers (start them with: dask worker ADDRESS)")
        time.sleep(0.2)
    if not paths:
        return
    for worker, missing in sorted(client.run(missing_paths, list(paths)).items()):
        if missing:
            raise ParallelError(f"Dask worker {worker} cannot see {missing[0]} (workers must "
                                f"see the same paths as this machine: a shared file system)")


@contextmanager
def _progress(enabled: bool, label: str, total: int) -> Iterator[Callable[[], None]]:
    """One rich progress bar on stderr; yields the function that advances it by one."""
    if not enabled:
        yield lambda: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(label, total=total)
        yield lambda: bar.advance(task)
