"""A model set's folder: every file hashed, written atomically, read back verified.

Writing (`write_set`) builds the whole set in a temporary sibling folder (``.NAME.tmp-PID-*``),
fsyncs every file and folder, writes the manifest last, then swaps the folder into place in one
step (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere two renames, the old set kept as
``.NAME.old-*`` until the new one is in place). Until that swap the old set at the target is
untouched and loadable; a crash leaves at most a temporary sibling, removed by the next save.

Reading (`read_v2`) refuses any file added, removed or changed against the manifest's ``files``
and a manifest whose own ``sha256`` does not match its content.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hapticpose.estimation.learned import schema
from hapticpose.estimation.learned.components import (
    COMPONENT_MANIFEST,
    WEIGHTS_FILE,
    ModelFileError,
    read_json,
)

MANIFEST_NAME = "manifest.json"
CALIBRATION_NAME = "calibration.json"
ENVELOPE_NAME = "envelope.json"
#: Component folders of a set, in load order.
COMPONENT_DIRS = ("observation", "critic", "transition", "motion")


@dataclass
class SetDocument:
    """A model set in memory, file by file, at the current format version.

    Attributes:
        manifest: the parsed ``manifest.json`` (checked by `schema.ModelSetManifest` on use).
        components: folder name → (parsed ``component.json``, bytes of ``weights.safetensors``).
        extras: ``calibration`` / ``envelope`` → parsed JSON object (absent keys: no file).
        source_version: the format version the set had on disk (1 for a converted set).
    """

    manifest: dict[str, Any]
    components: dict[str, tuple[Any, bytes]] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)
    source_version: int = schema.FORMAT_VERSION


# --- hashing ----------------------------------------------------------------------------------

def canonical_json(obj: Any) -> bytes:
    """The bytes a manifest's ``sha256`` is taken over (sorted keys, no whitespace)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def manifest_hash(manifest: dict[str, Any]) -> str:
    """sha256 of the manifest without its ``sha256`` key: names the whole set."""
    return hashlib.sha256(canonical_json({k: v for k, v in manifest.items()
                                          if k != "sha256"})).hexdigest()


def list_files(root: Path) -> dict[str, Path]:
    """Every file under ``root`` but the manifest, by relative posix path.

    Raises:
        ModelFileError: a symbolic link or anything but files and folders inside the set.
    """
    out = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in sorted(dirnames + filenames):
            path = Path(dirpath) / name
            if path.is_symlink():
                raise ModelFileError(f"{path}: a symbolic link inside a model set (refused)")
        for name in filenames:
            path = Path(dirpath) / name
            if not path.is_file():
                raise ModelFileError(f"{path}: not a regular file (refused in a model set)")
            rel = path.relative_to(root).as_posix()
            if rel != MANIFEST_NAME:
                out[rel] = path
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def hash_files(root: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``root`` but the manifest."""
    return {rel: _sha256(p) for rel, p in sorted(list_files(root).items())}


def verify_files(root: Path, files: dict[str, str]) -> None:
    """Refuse a set whose files differ from ``files`` (added, removed or changed).

    Raises:
        ModelFileError: naming the first differing file.
    """
    present = list_files(root)
    for rel in sorted(set(present) - set(files)):
        raise ModelFileError(f"{root / rel}: a file the manifest does not list (added after "
                             f"the set was saved; refused)")
    for rel in sorted(set(files) - set(present)):
        raise ModelFileError(f"{root / rel}: missing (the manifest lists it)")
    for rel, want in sorted(files.items()):
        if _sha256(present[rel]) != want:
            raise ModelFileError(f"{root / rel}: changed since the set was saved (sha256 does "
                                 f"not match the manifest)")


# --- provenance -------------------------------------------------------------------------------

_GIT: list[str | None] = []


def _git_commit() -> str | None:
    """The commit of the hapticpose checkout (``+dirty`` with local changes), or None."""
    if _GIT:
        return _GIT[0]
    import subprocess

    here = Path(__file__).resolve().parents[3]
    commit = None
    try:
        if (here / ".git").exists():
            out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"],
                                 capture_output=True, text=True, timeout=10)
            if out.returncode == 0:
                commit = out.stdout.strip()
                dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain",
                                        "--untracked-files=no"],
                                       capture_output=True, text=True, timeout=10)
                if dirty.returncode == 0 and dirty.stdout.strip():
                    commit += "+dirty"
    except (OSError, subprocess.SubprocessError):
        commit = None
    _GIT.append(commit)
    return commit


def _version(dist: str) -> str | None:
    import importlib.metadata

    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu() -> str | None:
    import platform

    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def provenance() -> dict[str, Any]:
    """What is making a set now: versions, the git commit if any, the CPU, the time (UTC)."""
    import datetime
    import platform

    return {
        "hapticpose_version": _version("hapticpose") or "unknown",
        "git_commit": _git_commit(),
        "python_version": platform.python_version(),
        "torch_version": _version("torch"), "numpy_version": _version("numpy"),
        "gtsam_version": _version("gtsam"),   # metadata: gtsam.__version__ is None
        "cpu": _cpu(), "platform": platform.platform(),
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


# --- writing ----------------------------------------------------------------------------------

def check_target(target: Path) -> None:
    """Refuse a save target that is not absent, an empty folder, or a model set.

    Raises:
        ModelFileError: a file, or a non-empty folder without a model-set manifest (replacing
            it would delete what it holds).
    """
    target = Path(target)
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise ModelFileError(f"{target}: exists and is not a folder; refusing to replace it "
                             f"with a model set")
    if target.is_dir() and any(target.iterdir()):
        manifest = target / MANIFEST_NAME
        ok = False
        if manifest.is_file():
            with contextlib.suppress(ModelFileError):
                data = read_json(manifest)
                ok = isinstance(data, dict) and data.get("format") == schema.MODELSET_FORMAT
        if not ok:
            raise ModelFileError(f"{target}: a non-empty folder that is not a model set; "
                                 f"refusing to replace it")
    parent = target.absolute().parent
    if parent.exists() and not parent.is_dir():
        raise ModelFileError(f"{parent}: not a folder")


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):   # some filesystems refuse fsync on folders
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _fsync_tree(root: Path) -> None:
    """Fsync every file and folder under ``root`` (folders deepest first)."""
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            fd = os.open(Path(dirpath) / name, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    for dirpath, _, _ in sorted(os.walk(root), key=lambda t: -len(t[0])):
        _fsync_dir(Path(dirpath))


def _permissions(root: Path) -> None:
    """Files 0666 and folders 0777 less the umask (mkstemp/mkdtemp make them private)."""
    umask = os.umask(0)
    os.umask(umask)
    for dirpath, _, filenames in os.walk(root):
        os.chmod(dirpath, 0o777 & ~umask)
        for name in filenames:
            os.chmod(Path(dirpath) / name, 0o666 & ~umask)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint)
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


#: Set by tests to force the two-rename swap.
_USE_EXCHANGE = [True]


def _swap_into_place(tmp: Path, target: Path) -> None:
    """Put the finished ``tmp`` at ``target``; an existing target is replaced only now."""
    if not target.exists():
        os.rename(tmp, target)
        return
    if _USE_EXCHANGE[0] and _exchange(tmp, target):
        shutil.rmtree(tmp, ignore_errors=True)        # tmp now holds the old set
        return
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-{os.getpid()}-", dir=target.parent))
    os.rmdir(old)
    os.rename(target, old)
    try:
        os.rename(tmp, target)
    except BaseException:
        os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _remove_stale_siblings(target: Path) -> None:
    """Temporary folders of saves to ``target`` whose process is gone (killed mid-save)."""
    for kind in ("tmp", "old"):
        for p in target.parent.glob(f".{target.name}.{kind}-*"):
            try:
                pid = int(p.name[len(f".{target.name}.{kind}-"):].split("-", 1)[0])
            except ValueError:
                continue
            if pid == os.getpid():
                continue
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                if kind == "old" and not target.exists():
                    continue   # the previous set, left by a crash between two renames: keep
                shutil.rmtree(p, ignore_errors=True)
            except PermissionError:
                pass


def write_set(target: Path, fill: Callable[[Path], dict[str, Any]]) -> dict[str, Any]:
    """Write a model set to ``target`` atomically.

    Args:
        target: the set's folder (absent, empty, or an existing model set to replace).
        fill: writes every file but the manifest into the folder it is given and returns the
            manifest without ``files`` and ``sha256``.

    Returns:
        The manifest written (validated by `schema.ModelSetManifest`).

    Raises:
        ModelFileError: a target that may not be replaced, or a manifest the schema refuses.
        OutputWriteError: a write failed (disk full, read-only file system...); the temporary
            folder is removed and ``target`` is left as it was.
    """
    from hapticpose.data.errors import OutputWriteError
    from hapticpose.data.store import atomic_write_bytes

    target = Path(target).absolute()
    check_target(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_siblings(target)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-{os.getpid()}-",
                                    dir=target.parent))
    except OSError as exc:
        raise OutputWriteError(target, exc.strerror or exc) from None
    try:
        manifest = dict(fill(tmp))
        manifest["files"] = hash_files(tmp)
        manifest["sha256"] = manifest_hash(manifest)
        try:
            schema.validate(schema.ModelSetManifest, manifest, str(target / MANIFEST_NAME))
        except ValueError as exc:
            raise ModelFileError(str(exc)) from None
        atomic_write_bytes(tmp / MANIFEST_NAME,
                           (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
        _permissions(tmp)
        _fsync_tree(tmp)
        _swap_into_place(tmp, target)
        _fsync_dir(target.parent)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):  # name the set, not a file of its temporary folder
            reason = exc.reason if isinstance(exc, OutputWriteError) else exc.strerror or exc
            raise OutputWriteError(target, reason) from None
        raise
    return manifest


def write_document(directory: Path, doc: SetDocument) -> dict[str, Any]:
    """The files of ``doc`` into ``directory`` (for `write_set`); returns its manifest."""
    from hapticpose.data.store import atomic_write_bytes, atomic_write_json

    for name, (data, blob) in doc.components.items():
        atomic_write_bytes(directory / name / WEIGHTS_FILE, blob)
        atomic_write_json(directory / name / COMPONENT_MANIFEST, data)
    for key, name in (("calibration", CALIBRATION_NAME), ("envelope", ENVELOPE_NAME)):
        if doc.extras.get(key) is not None:
            atomic_write_json(directory / name, doc.extras[key])
    return {k: v for k, v in doc.manifest.items() if k not in ("files", "sha256")}


# --- reading ----------------------------------------------------------------------------------

def read_manifest(directory: Path) -> dict[str, Any]:
    """The parsed manifest of a model-set folder, any version (format string checked).

    Raises:
        ModelFileError: not a folder, no manifest, not JSON, not a hapticpose model set.
    """
    d = Path(directory)
    if not d.is_dir():
        hint = ""
        left = sorted(d.parent.glob(f".{d.name}.old-*")) if d.parent.is_dir() else []
        if left:
            hint = f"; an interrupted save left the previous set at {left[0]}"
        raise ModelFileError(f"{d}: not a directory (expected a model set from "
                             f"`hapticpose train`){hint}")
    mpath = d / MANIFEST_NAME
    if not mpath.is_file():
        raise ModelFileError(f"{mpath}: missing (not a model set from `hapticpose train`)")
    manifest = read_json(mpath)
    if not isinstance(manifest, dict) or manifest.get("format") != schema.MODELSET_FORMAT:
        raise ModelFileError(f"{mpath}: not a hapticpose model set manifest")
    return manifest


def read_v2(directory: Path, manifest: dict[str, Any]) -> SetDocument:
    """Read a version-2 set (`read_hashed` with the version-2 schema)."""
    return read_hashed(directory, manifest, schema.ModelSetManifestV2, 2)


def read_v3(directory: Path, manifest: dict[str, Any]) -> SetDocument:
    """Read a version-3 (current) set (`read_hashed`)."""
    return read_hashed(directory, manifest, schema.ModelSetManifest, 3)


def read_hashed(directory: Path, manifest: dict[str, Any], manifest_schema: type,
                version: int) -> SetDocument:
    """Read a hashed set: schema, the manifest's own hash, every file's hash, then the files.

    Raises:
        ModelFileError: the first problem, naming the file (and the key for schema errors).
    """
    d = Path(directory)
    mpath = d / MANIFEST_NAME
    try:
        man = schema.validate(manifest_schema, manifest, str(mpath))
    except ValueError as exc:
        raise ModelFileError(str(exc)) from None
    if manifest_hash(manifest) != man.sha256:
        raise ModelFileError(f"{mpath}: changed since the set was saved (its sha256 does not "
                             f"match its content)")
    verify_files(d, man.files)
    doc = SetDocument(manifest=manifest, source_version=version)
    for ref in (man.components.observation, man.components.critic, man.components.transition,
                man.components.motion, man.components.stream_observation):
        if ref is None:
            continue
        cdir = d / ref.dir
        for name in (COMPONENT_MANIFEST, WEIGHTS_FILE):
            if f"{ref.dir}/{name}" not in man.files:
                raise ModelFileError(f"{cdir / name}: missing (the manifest lists no such file)")
        doc.components[ref.dir] = (read_json(cdir / COMPONENT_MANIFEST),
                                   (cdir / WEIGHTS_FILE).read_bytes())
    for key, name, entry in (("calibration", CALIBRATION_NAME, man.calibration),
                             ("envelope", ENVELOPE_NAME, man.envelope)):
        if entry is None:
            if name in man.files:
                raise ModelFileError(f"{d / name}: present but the manifest's {key!r} is null")
            continue
        if name not in man.files:
            raise ModelFileError(f"{d / name}: missing (the manifest names it)")
        doc.extras[key] = read_json(d / name)
    return doc
