"""Load episodes from paths: published pickles or the project's own store, recursively.

De-duplicates by content (the published cyl30 folders contain byte-identical copies), reports
bad files without losing the good ones, and shows a progress bar on long loads.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from hapticpose.data.episode import Episode
from hapticpose.data.errors import DatasetError
from hapticpose.data.published import PICKLE_SUFFIXES, read_published_file
from hapticpose.data.store import EPISODE_SUFFIX, EpisodeStore, read_episode_file

#: Where the tests look for the published dataset, beside the checkout (docs/formats.md).
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / \
    "haptic_pose_estimation"


@dataclass
class LoadResult:
    """What a load found.

    Attributes:
        episodes: unique, valid episodes, in sorted file order.
        files: number of episode files considered.
        duplicates_skipped: files whose content equals an earlier file's.
        errors: one `DatasetError` per bad file (each names the file).
    """

    episodes: list[Episode] = field(default_factory=list)
    files: int = 0
    duplicates_skipped: int = 0
    errors: list[DatasetError] = field(default_factory=list)
    files_per_object: Counter = field(default_factory=Counter)
    duplicates_per_object: Counter = field(default_factory=Counter)
    _seen: set[str] = field(default_factory=set, repr=False)

    def add(self, ep: Episode, keep: bool = True) -> None:
        """Count one read episode; keep it unless its content was seen before.

        Nor keep it when ``keep`` is False, e.g. another object than asked for.
        """
        self.files_per_object[ep.object] += 1
        if ep.content_hash in self._seen:
            self.duplicates_skipped += 1
            self.duplicates_per_object[ep.object] += 1
            return
        self._seen.add(ep.content_hash)
        if keep:
            self.episodes.append(ep)

    def merge(self, other: LoadResult) -> None:
        """Take in another load: its counts and errors, and its episodes not already here."""
        self.files += other.files
        self.errors += other.errors
        self.duplicates_skipped += other.duplicates_skipped
        self.files_per_object += other.files_per_object
        self.duplicates_per_object += other.duplicates_per_object
        for ep in other.episodes:
            self.files_per_object[ep.object] -= 1  # counted by `other` already; add counts again
            self.add(ep)

    def by_object(self) -> dict[str, list[Episode]]:
        """Episodes grouped by object name."""
        out: dict[str, list[Episode]] = {}
        for ep in self.episodes:
            out.setdefault(ep.object, []).append(ep)
        return out


def find_episode_files(paths: Iterable[str | Path]) -> list[Path]:
    """All episode files below ``paths`` (files are taken as they are), sorted, absolute.

    Raises:
        DatasetError: a path does not exist, or no episode file is found at all.
    """
    found: list[Path] = []
    for raw in paths:
        p = Path(raw).absolute()
        if not p.exists():
            raise DatasetError("path does not exist", path=str(p))
        if p.is_file():
            found.append(p)
            continue
        if EpisodeStore.is_store(p):
            found.extend(EpisodeStore(p).files())
            continue
        hits = [f for f in p.rglob("*") if f.is_file() and not f.name.startswith(".")
                and (f.suffix in PICKLE_SUFFIXES or f.suffix == EPISODE_SUFFIX)]
        if not hits:
            raise DatasetError(f"no episode files (*{', *'.join(PICKLE_SUFFIXES)}, "
                               f"*{EPISODE_SUFFIX}) below this directory", path=str(p))
        found.extend(sorted(hits))
    unique: dict[Path, None] = dict.fromkeys(found)
    return list(unique)


def read_any_episode(path: Path) -> Episode:
    """Read one file as a store ``.npz`` or a published pickle, by its suffix."""
    if path.suffix == EPISODE_SUFFIX:
        return read_episode_file(path)
    return read_published_file(path)


class BadFilesError(DatasetError):
    """Some input files are bad and the caller did not ask to skip them.

    Attributes:
        errors: one `DatasetError` per bad file, each naming it.
    """

    def __init__(self, errors: Sequence[DatasetError]):
        self.errors = list(errors)
        first = self.errors[0]
        more = len(self.errors) - 1
        also = f" (and {more} more bad file{'s' if more > 1 else ''})" if more else ""
        super().__init__(f"{first.reason}{also}; --skip-bad proceeds without bad files",
                         path=first.path, row=first.row)


def load_episodes(paths: str | Path | Sequence[str | Path], *, skip_bad: bool = False,
                  progress: bool | None = None, objects: Sequence[str] | None = None,
                  strict: bool | None = None) -> LoadResult:
    """Load all episodes below ``paths``.

    Args:
        paths: files or directories (published layout or a store), searched recursively.
        skip_bad: collect bad files in ``errors`` and go on with the good ones; by default any
            bad file is an error (every file is still read, so the error counts them all).
        progress: show a progress bar (default: when there are more than 50 files and stderr is
            a terminal).
        objects: keep only these object names.
        strict: the former name of ``not skip_bad`` (``strict=False`` skips bad files).

    Returns:
        A `LoadResult`.

    Raises:
        DatasetError: a path is missing or empty.
        BadFilesError: a bad file, unless ``skip_bad``.
    """
    if strict is not None:
        skip_bad = not strict
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files = find_episode_files(paths)
    result = LoadResult(files=len(files))
    for path in _progress(files, progress, "loading episodes"):
        try:
            ep = read_any_episode(path)
        except DatasetError as exc:
            result.errors.append(exc)
            continue
        result.add(ep, keep=objects is None or ep.object in objects)
    if result.errors and not skip_bad:
        raise BadFilesError(result.errors)
    return result


def skipped_files(errors: Sequence[DatasetError]) -> list[dict[str, str]]:
    """``[{"file", "reason"}]`` of the files a ``skip_bad`` load left out (for reports)."""
    out = []
    for e in errors:
        reason = e.reason if e.row is None else f"row {e.row}: {e.reason}"
        out.append({"file": e.path or "", "reason": reason})
    return out


def _progress(items: list, enabled: bool | None, label: str) -> Iterable:
    import sys

    if enabled is None:
        enabled = len(items) > 50 and sys.stderr.isatty()
    if not enabled:
        return items
    from rich.progress import track

    return track(items, description=label, transient=True, console=_stderr_console())


def _stderr_console():  # noqa: ANN202
    from rich.console import Console

    return Console(stderr=True)


def summarize(result: LoadResult) -> dict:
    """A JSON-able summary: episodes, rows, per object, duplicates, end reasons, sessions."""
    per_object: dict[str, dict] = {}
    for obj, eps in sorted(result.by_object().items()):
        per_object[obj] = {
            "files": int(result.files_per_object.get(obj, len(eps))),
            "duplicates_skipped": int(result.duplicates_per_object.get(obj, 0)),
            "episodes": len(eps),
            "rows": int(sum(len(e) for e in eps)),
            "end_reasons": dict(sorted(Counter(e.end_reason for e in eps).items())),
            "plans": len({e.plan for e in eps if e.plan}),
        }
    sessions = Counter(
        tuple(sorted(e.settings.items())) for e in result.episodes if e.settings)
    return {
        "files": result.files,
        "episodes": len(result.episodes),
        "rows": int(sum(len(e) for e in result.episodes)),
        "duplicates_skipped": result.duplicates_skipped,
        "bad_files": len(result.errors),
        "errors": [str(e) for e in result.errors],
        "end_reasons": dict(sorted(Counter(e.end_reason for e in result.episodes).items())),
        "objects": per_object,
        "sessions": [{"settings": dict(k), "episodes": n} for k, n in sessions.most_common()],
    }
