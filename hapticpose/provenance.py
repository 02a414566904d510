"""What made a report or a model set: versions, the source commit and the CPU, as a JSON dict.

Cheap to import and to call: versions come from the installed package metadata (nothing heavy is
imported), the commit from ``git`` when the package runs from a checkout, and the result is
cached for the process.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

#: Distributions whose versions decide the numbers a report or a model set holds.
PACKAGES = ("hapticpose", "numpy", "torch", "gtsam", "scipy")


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_commit(directory: Path) -> str | None:
    """HEAD of the checkout holding ``directory`` (``+dirty`` when modified), or None."""
    try:
        def git(*args: str) -> str:
            return subprocess.run(["git", "-C", str(directory), *args], capture_output=True,
                                  text=True, timeout=5, check=True).stdout.strip()

        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "") if commit else None


def _cpu() -> dict[str, Any]:
    model = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    # the instruction sets the fast paths choose by (bf16 matmuls)
    native = sorted(f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags)
    return {"model": model, "machine": platform.machine(), "cores": os.cpu_count(),
            "features": native}


@functools.lru_cache(maxsize=1)
def _cached() -> dict[str, Any]:
    return {
        "versions": {name: _version(name) for name in PACKAGES},
        "commit": _git_commit(Path(__file__).resolve().parent),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": _cpu(),
    }


def provenance() -> dict[str, Any]:
    """What this process runs on, as a JSON-able dict (a fresh copy per call).

    Keys: ``versions`` {hapticpose, numpy, torch, gtsam, scipy}, ``commit``, ``python``,
    ``platform``, ``cpu`` {model, machine, cores, features}. ``commit`` is the git HEAD of the
    source the package runs from (suffixed ``+dirty`` when tracked files are modified), or None
    outside a checkout; a version is None when that package is not installed.
    """
    import copy

    return copy.deepcopy(_cached())
