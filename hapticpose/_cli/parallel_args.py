"""The batch commands' ``--jobs N`` / ``--scheduler ADDRESS`` / ``--threads-per-job T`` options."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from hapticpose._cli.common import int_range
from hapticpose.parallel import MAX_JOBS, ParallelConfig, prestart


def add_parallel_arguments(p: argparse.ArgumentParser) -> None:
    """Add the options choosing where the command's episodes run (`hapticpose.parallel`)."""
    g = p.add_argument_group("parallel runs (same output for any choice; docs/parallel.md)")
    g.add_argument("--jobs", type=int_range(1, MAX_JOBS), default=1, metavar="N",
                   help="local worker processes (default 1: in this process)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster: the scheduler's address, e.g. "
                        "tcp://10.0.0.5:8786 (workers must see the same paths)")
    g.add_argument("--threads-per-job", type=int_range(1, MAX_JOBS), default=1, metavar="T",
                   dest="threads_per_job",
                   help="torch/BLAS threads per worker and for --jobs 1 (default 1)")


def parallel_config(a: argparse.Namespace, progress: bool = True) -> ParallelConfig:
    """The `ParallelConfig` of parsed options (``--skip-bad`` when the command has it)."""
    return ParallelConfig(jobs=a.jobs, scheduler=a.scheduler, threads=a.threads_per_job,
                          progress=progress, skip_bad=bool(getattr(a, "skip_bad", False)))


def start_workers(a: argparse.Namespace, modules: Sequence[str],
                  estimators: Sequence[str] = ()) -> None:
    """With ``--jobs N``, start the local workers' fork server now.

    The server imports ``modules`` and the modules of the registered ``estimators``.

    Called before the command loads anything, so the workers' imports overlap its own.
    """
    from hapticpose.estimation.registry import ESTIMATORS, estimator_module

    backends = [estimator_module(n) for n in estimators if n in ESTIMATORS]
    prestart(parallel_config(a, progress=False), [*modules, *backends])
