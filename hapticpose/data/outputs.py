"""Checks on a command's output paths, made before any work starts.

A command writes only the outputs it is asked for, and never over one of its inputs: an output
file must not be an input file, an input episode or anything inside an input model set; an
output directory must not hold an input; and the place itself must be writable (parent a
directory, a file not a directory, a directory not a file, not an empty string). Each problem
is one `OutputPathError` naming the option and the path, raised before loading or computing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal

from hapticpose.data.errors import OutputPathError

#: Suffixes of files the loader takes as episodes.
_EPISODE_SUFFIXES = (".pickle", ".pkl", ".npz")

Kind = Literal["file", "dir", "store", "modelset"]


def _real(p: str | Path) -> Path:
    return Path(os.path.realpath(Path(p).expanduser()))


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or child.is_relative_to(parent)


def _format_of(directory: Path) -> str | None:
    mp = directory / "manifest.json"
    try:
        if not mp.is_file() or mp.stat().st_size > 64 * 2**20:
            return None
        raw = json.loads(mp.read_bytes())
    except (OSError, ValueError):
        return None
    return raw.get("format") if isinstance(raw, dict) else None


def check_output(path: str | Path | None, *, flag: str = "--out", kind: Kind = "file",
                 inputs: Iterable[str | Path] = (), models: Iterable[str | Path] = ()) -> Path:
    """Check one output path; returns it as an absolute path.

    Args:
        path: the output the user named.
        flag: the option that named it (for the message).
        kind: ``file``; ``dir`` (any directory, e.g. plots); ``store`` (an episode store:
            absent, empty or already a store); ``modelset`` (absent, empty or a model set).
        inputs: the command's input files and directories (episodes, logs).
        models: model-set directories the command reads.

    Raises:
        OutputPathError: the path is empty, unwritable, of the wrong kind, or would write over
            or into an input.
    """
    if path is None or not str(path).strip():
        raise OutputPathError(f"{flag} is empty")
    p = Path(path).expanduser().absolute()
    real = _real(p)
    exists = real.exists()
    if kind == "file":
        if exists and real.is_dir():
            raise OutputPathError(f"{flag} {p} is a directory, expected a file name")
        if exists and not real.is_file():
            raise OutputPathError(f"{flag} {p} exists and is not a regular file")
    else:
        if exists and not real.is_dir():
            raise OutputPathError(f"{flag} {p} is a file, expected a directory")
        if exists and kind in ("store", "modelset") and any(real.iterdir()):
            want = "hapticpose-episode-store" if kind == "store" else "hapticpose-modelset"
            if _format_of(real) != want:
                what = "an episode store" if kind == "store" else "a model set"
                raise OutputPathError(f"{flag} {p} is a non-empty directory that is not {what}; "
                                      "name a new or empty directory")
    _check_parent(p, flag, exists)
    for m in models:
        mr = _real(m)
        if _inside(real, mr) or (kind != "file" and _inside(mr, real)):
            raise OutputPathError(f"{flag} {p} would write into the model set {m} it reads")
    for raw in inputs:
        ir = _real(raw)
        if real == ir:
            raise OutputPathError(f"{flag} {p} is one of the command's inputs")
        if kind != "file" and _inside(ir, real):
            raise OutputPathError(f"{flag} {p} holds the input {raw}; writing there could "
                                  "replace it")
        if kind == "file" and exists and ir.is_dir() and _inside(real, ir) \
                and real.suffix in _EPISODE_SUFFIXES:
            raise OutputPathError(f"{flag} {p} is an input episode (below {raw})")
    return p


def _check_parent(p: Path, flag: str, exists: bool) -> None:
    if exists:
        target = _real(p).parent if _real(p).is_file() else _real(p)
    else:
        target = p.parent
        while not target.exists() and target != target.parent:
            if target.is_symlink():  # a dangling link: creating below it would fail late
                raise OutputPathError(f"{flag} {p}: {target} is a broken symlink")
            target = target.parent
        if not target.is_dir():
            raise OutputPathError(f"{flag} {p}: {target} is not a directory")
    if not os.access(target, os.W_OK | os.X_OK):
        raise OutputPathError(f"{flag} {p}: cannot write in {target}")


def check_outputs(outputs: Sequence[tuple[str, str | Path | None, Kind]], *,
                  inputs: Iterable[str | Path] = (), models: Iterable[str | Path] = ()
                  ) -> list[Path | None]:
    """`check_output` for each ``(flag, path, kind)`` given (``None`` and ``-`` skipped).

    Also checks that no two name the same place, and that none lies inside a ``modelset`` output
    (that folder is replaced as a whole and may hold nothing else: a report inside it would be
    deleted by the save or would make the set unloadable).

    Returns:
        The absolute paths, ``None`` where none was given.
    """
    inputs, models = list(inputs), list(models)
    out: list[Path | None] = []
    seen: dict[Path, tuple[str, Kind]] = {}
    for flag, path, kind in outputs:
        if path is None or str(path) == "-":
            out.append(None)
            continue
        p = check_output(path, flag=flag, kind=kind, inputs=inputs, models=models)
        real = _real(p)
        if real in seen:
            raise OutputPathError(f"{flag} and {seen[real][0]} both name {p}")
        for other, (other_flag, other_kind) in seen.items():
            for inner, inner_flag, outer, outer_flag, outer_kind in (
                    (real, flag, other, other_flag, other_kind),
                    (other, other_flag, real, flag, kind)):
                if outer_kind == "modelset" and _inside(inner, outer):
                    raise OutputPathError(f"{inner_flag} {inner} lies inside the model set "
                                          f"{outer_flag} {outer} writes; name a path outside it")
        seen[real] = (flag, kind)
        out.append(p)
    return out


def save_figure(fig, path: str | Path, **savefig_kwargs) -> Path:  # noqa: ANN001 - a matplotlib Figure
    """Render ``fig`` in memory and write it atomically: a kill never leaves a partial image."""
    import io

    from hapticpose.data.store import atomic_write_bytes

    p = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=p.suffix.lstrip(".") or "png", **savefig_kwargs)
    atomic_write_bytes(p, buf.getvalue())
    return p
