"""The project's own episode store: one ``.npz`` per episode plus a JSON manifest.

Nothing here unpickles: arrays are written and read with ``allow_pickle=False`` and metadata is
JSON. Every write goes to a temporary file in the same directory and is renamed into place, so a
crash leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import tempfile
import zipfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.data.errors import DatasetError, OutputWriteError
from hapticpose.data.limits import (
    MAX_ARRAY_BYTES,
    MAX_DECOMPRESSED_BYTES,
    MAX_MANIFEST_BYTES,
    MAX_ROWS,
    mib,
    read_limited,
)

STORE_FORMAT = "hapticpose-episode-store"
STORE_VERSION = 1
MANIFEST_NAME = "manifest.json"
EPISODE_SUFFIX = ".npz"
_ARRAY_KEYS = ("time", "features", "action", "pose", "setpoint")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename).

    Raises:
        OutputWriteError: the folder, the temporary file or the rename failed (disk full, a
            read-only file system...); the temporary file is removed, ``path`` is unchanged.
    """
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputWriteError(path, exc.strerror or exc) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise OutputWriteError(path, exc.strerror or exc) from None
        raise


def atomic_write_json(path: Path, obj: Any, *, sort_keys: bool = True) -> None:
    """Write ``obj`` as pretty JSON to ``path`` atomically (numpy values and paths converted)."""
    text = json.dumps(obj, indent=2, sort_keys=sort_keys, default=json_default)
    atomic_write_bytes(Path(path), (text + "\n").encode())


def json_default(obj: Any) -> Any:
    """``json.dump``'s ``default``: NumPy scalars and arrays as Python values, paths as str."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _episode_metadata(ep: Episode) -> dict[str, Any]:
    return {
        "name": ep.name, "object": ep.object, "end_reason": ep.end_reason,
        "settings": ep.settings, "source": ep.source, "content_hash": ep.content_hash,
        "plan": ep.plan, "rows": len(ep),
    }


_WIDTHS = {"time": 1, "features": 6, "action": 2, "pose": 3, "setpoint": 2}


def _npy_bytes(arr: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    return buf.getvalue()


def episode_to_npz_bytes(ep: Episode) -> bytes:
    """Serialise an episode to the bytes of an ``.npz`` (a valid archive for `numpy.load`).

    One float64 ``table`` (T, n) holds every array side by side (column layout in the metadata),
    and ``metadata_json`` holds the rest as a JSON string. Members are stored uncompressed with
    sizes in their local headers, which lets `read_episode_file` read them without the zip
    machinery (several times faster than `numpy.load`).
    """
    import io

    present = [k for k in _ARRAY_KEYS if getattr(ep, k) is not None]
    table = np.column_stack([np.asarray(getattr(ep, k)).reshape(len(ep), -1) for k in present])
    meta = _episode_metadata(ep)
    # A list, not a dict: JSON is written with sorted keys and the order matters.
    meta["columns"] = [[k, _WIDTHS[k]] for k in present]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("table.npy", _npy_bytes(np.ascontiguousarray(table, dtype="<f8")))
        zf.writestr("metadata_json.npy", _npy_bytes(np.array(json.dumps(meta, sort_keys=True))))
    return buf.getvalue()


_LOCAL_HEADER = struct.Struct("<4s2B4HL2L2H")
_NPY_HEADER = re.compile(rb"\{'descr': '([<|][fU]\d+)', 'fortran_order': False, "
                         rb"'shape': \((\d*),? ?(\d*),?\), \}")


def _fast_members(data: bytes) -> dict[str, np.ndarray] | None:
    """Parse the stored members of an archive written by `episode_to_npz_bytes`, or ``None``."""
    out: dict[str, np.ndarray] = {}
    pos = 0
    while data[pos:pos + 4] == b"PK\x03\x04":
        if len(data) - pos < _LOCAL_HEADER.size:
            return None
        (_, _, _, flags, method, _, _, _, csize, usize, nlen, xlen) = _LOCAL_HEADER.unpack_from(
            data, pos)
        if method != 0 or flags & 0x09 or csize != usize:  # 0x01: encrypted, 0x08: sizes after
            return None
        name = data[pos + 30:pos + 30 + nlen].decode("ascii", "replace")
        start = pos + 30 + nlen + xlen
        member = data[start:start + csize]
        if len(member) != csize or member[:8] != b"\x93NUMPY\x01\x00":
            return None
        hlen = int.from_bytes(member[8:10], "little")
        m = _NPY_HEADER.match(member[10:10 + hlen].rstrip(b" \n"))
        if m is None:
            return None
        shape = tuple(int(d) for d in m.groups()[1:] if d)
        try:  # a damaged header (a zero or odd item size): the zip path names the damage
            arr = np.frombuffer(member, dtype=np.dtype(m.group(1).decode()), offset=10 + hlen)
        except (TypeError, ValueError):
            return None
        if arr.size != math.prod(shape):
            return None
        out[name.removesuffix(".npy")] = arr.reshape(shape)
        pos = start + csize
    return out or None


def write_episode_file(path: str | Path, ep: Episode) -> Path:
    """Write one episode to ``path`` (``.npz``) atomically."""
    p = Path(path)
    atomic_write_bytes(p, episode_to_npz_bytes(ep))
    return p


def _checked_npy(data: bytes, name: str, path: str) -> np.ndarray:
    """One ``.npy`` member, its header checked against its data before numpy allocates."""
    import io

    fh = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"npy format version {version} is not supported")
    except (ValueError, SyntaxError, EOFError, TypeError) as exc:
        raise DatasetError(f"corrupt member {name} ({exc})", path=path) from None
    if dtype.hasobject:
        raise DatasetError(f"member {name} holds Python objects (refused)", path=path)
    need = dtype.itemsize * int(np.prod(shape, dtype=object))
    if need > MAX_ARRAY_BYTES or need != len(data) - fh.tell():
        raise DatasetError(f"member {name} declares a {shape} {dtype} array ({mib(need)}) that "
                           f"its {len(data) - fh.tell()} bytes of data do not match", path=path)
    arr = np.frombuffer(data, dtype=dtype, offset=fh.tell())
    return arr.reshape(shape, order="F" if fortran else "C")


def _zip_members(data: bytes, path: str) -> dict[str, np.ndarray]:
    """Members of an ``.npz`` another tool wrote (maybe deflated), sizes checked first.

    The declared uncompressed sizes come from the zip directory; zipfile never inflates a member
    past its declared size (a lying size fails its CRC), so checking them bounds the memory.
    """
    import io

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_DECOMPRESSED_BYTES:
                raise DatasetError(f"archive inflates to {mib(total)}, more than the limit of "
                                   f"{mib(MAX_DECOMPRESSED_BYTES)}", path=path)
            out = {}
            for info in infos:
                if not info.filename.endswith(".npy"):
                    continue
                out[info.filename.removesuffix(".npy")] = _checked_npy(
                    zf.read(info), info.filename, path)
            return out
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError,
            ValueError, OSError, RuntimeError) as exc:  # RuntimeError: an encrypted member
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"corrupt episode file ({type(exc).__name__}: {exc})",
                           path=path) from None


def read_episode_file(path: str | Path) -> Episode:
    """Read one episode ``.npz`` written by this module.

    Raises:
        DatasetError: not a valid episode file, or one beyond the size limits.
    """
    p = Path(path).absolute()
    data = read_limited(p)
    members = _fast_members(data)
    if members is None:  # written by another tool, or damaged: read it member by member
        members = _zip_members(data, str(p))
    if "metadata_json" not in members or "table" not in members:
        raise DatasetError("not a hapticpose episode file (no table/metadata_json)", path=str(p))
    text = members["metadata_json"]
    if text.dtype.kind != "U" or text.ndim != 0:
        raise DatasetError("episode metadata must be one JSON string", path=str(p))
    from hapticpose.data.manifest import parse_metadata

    meta = parse_metadata(str(text), str(p))
    table = members["table"]
    if table.dtype.kind != "f":
        raise DatasetError(f"episode table must be float, got {table.dtype}", path=str(p))
    columns = list(meta.columns)
    if table.ndim != 2 or table.shape[1] != sum(w for _, w in columns):
        raise DatasetError(f"table shape {table.shape} does not match columns {columns}",
                           path=str(p))
    if table.shape[0] > MAX_ROWS:
        raise DatasetError(f"episode has {table.shape[0]} rows, more than the limit of "
                           f"{MAX_ROWS}", path=str(p))
    arrays, start = {}, 0
    for key, width in columns:
        if key not in _WIDTHS or _WIDTHS[key] != width or key in arrays:
            raise DatasetError(f"unknown or repeated column block {key!r} of width {width}",
                               path=str(p))
        block = table[:, start:start + width]
        arrays[key] = block[:, 0] if key == "time" else block
        start += width
    missing = [k for k in ("time", "features", "action") if k not in arrays]
    if missing:
        raise DatasetError(f"episode file lacks arrays {missing}", path=str(p))
    return Episode(name=meta.name, object=meta.object, end_reason=meta.end_reason,
                   settings=dict(meta.settings), source=str(p), content_hash=meta.content_hash,
                   plan=meta.plan, **arrays)


def _safe_filename(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in name.replace("/", "__"))
    return keep[:150] or "episode"


def episode_filename(ep: Episode) -> str:
    """The store file name of ``ep``: its sanitised name plus a hash of name and content.

    Sanitising maps ``states a``, ``states_a`` and ``states+a`` to one string; the hash keeps
    their files apart, and an episode written again (same name, same content) reuses its file.
    """
    import hashlib

    key = hashlib.sha256(f"{ep.name}\0{ep.content_hash}".encode()).hexdigest()[:16]
    return f"{_safe_filename(ep.name)}-{key}{EPISODE_SUFFIX}"


class EpisodeStore:
    """A directory of episode ``.npz`` files with a JSON manifest.

    Layout::

        DIR/manifest.json        {"format", "version", "episodes": [{"file", "name", ...}]}
        DIR/episodes/<name>-<hash>.npz

    Every manifest entry's file must resolve inside DIR (no ``..``, no absolute path, no
    symlink out); anything else is refused before it is opened.

    Args:
        root: the store directory (created on first write).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.episode_dir = self.root / "episodes"

    @property
    def manifest_path(self) -> Path:
        """Path of the JSON manifest."""
        return self.root / MANIFEST_NAME

    @staticmethod
    def is_store(path: str | Path) -> bool:
        """Whether ``path`` is a store directory (its manifest says this format)."""
        mp = Path(path) / MANIFEST_NAME
        try:
            if not mp.is_file() or mp.stat().st_size > MAX_MANIFEST_BYTES:
                return False
            raw = json.loads(mp.read_bytes())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return False
        return isinstance(raw, dict) and raw.get("format") == STORE_FORMAT

    def _validated(self):  # noqa: ANN202 - a StoreManifest (pydantic, imported lazily)
        from hapticpose.data.manifest import parse_manifest

        mp = str(self.manifest_path)
        try:
            size = self.manifest_path.stat().st_size
            if size > MAX_MANIFEST_BYTES:
                raise DatasetError(f"manifest is {mib(size)}, more than the limit of "
                                   f"{mib(MAX_MANIFEST_BYTES)}", path=mp)
            text = self.manifest_path.read_bytes()
        except OSError as exc:
            raise DatasetError(f"unreadable manifest ({exc.strerror})", path=mp) from None
        return parse_manifest(text, mp)

    def manifest(self) -> dict[str, Any]:
        """The validated manifest as a dict (an empty one when the store does not exist yet).

        Raises:
            DatasetError: the manifest is unreadable or of a wrong shape (naming the key).
        """
        if not self.manifest_path.exists():
            return {"format": STORE_FORMAT, "version": STORE_VERSION, "episodes": []}
        return self._validated().model_dump()

    def write(self, episodes: Iterable[Episode], *, manifest_every: int = 25,
              on_written: Callable[[Episode], None] | None = None) -> list[Path]:
        """Add episodes and rewrite the manifest atomically.

        An episode replaces an existing entry of the same name from an earlier write (its file
        is removed once the new manifest is in place); episodes of one call are all kept, each
        in its own file (`episode_filename`). The manifest is rewritten every
        ``manifest_every`` episodes and at the end, so a crash loses at most the entries of the
        last few files (their ``.npz`` files stay readable). A new store gets its (empty)
        manifest before the first episode file: a write that fails part-way (a full disk)
        leaves a store that the same command can write into again, reusing the files already
        there, never a folder of episode files that is not a store.
        """
        manifest = self.manifest()
        old = {e["name"]: e for e in manifest["episodes"]}
        new: dict[str, dict[str, Any]] = {}
        replaced: list[str] = []
        written = []

        def save() -> None:
            manifest["episodes"] = [*old.values(), *new.values()]
            atomic_write_json(self.manifest_path, manifest)

        if not self.manifest_path.exists():
            save()
        for i, ep in enumerate(episodes, 1):
            fname = episode_filename(ep)
            path = write_episode_file(self.episode_dir / fname, ep)
            entry = _episode_metadata(ep)
            entry["file"] = f"episodes/{fname}"
            if ep.name in old:
                replaced.append(old.pop(ep.name)["file"])
            new[entry["file"]] = entry
            written.append(path)
            if i % manifest_every == 0:
                save()
            if on_written is not None:
                on_written(ep)
        save()
        kept = {e["file"] for e in manifest["episodes"]}
        for rel in replaced:
            if rel not in kept:
                self._resolve(rel, "episodes[]").unlink(missing_ok=True)
        return written

    def _resolve(self, rel: str, where: str) -> Path:
        from hapticpose.data.manifest import resolve_inside

        return resolve_inside(self.root, rel, where, str(self.manifest_path))

    def files(self) -> list[Path]:
        """Episode files listed in the manifest, in manifest order, each inside the store.

        Raises:
            DatasetError: the manifest is bad, or an entry resolves outside the store.
        """
        m = self._validated()
        return [self._resolve(e.file, f"episodes[{i}].file") for i, e in enumerate(m.episodes)]

    def load(self) -> list[Episode]:
        """Load every episode of the store."""
        return [read_episode_file(p) for p in self.files()]
