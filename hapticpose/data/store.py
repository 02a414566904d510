"""The project's own episode store: one ``.npz`` per episode plus a JSON manifest.

Nothing here unpickles: arrays are written and read with ``allow_pickle=False`` and metadata is
JSON. Every write goes to a temporary file in the same directory and is renamed into place, so a
crash leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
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
from hapticpose.data.errors import DatasetError

STORE_FORMAT = "hapticpose-episode-store"
STORE_VERSION = 1
MANIFEST_NAME = "manifest.json"
EPISODE_SUFFIX = ".npz"
_ARRAY_KEYS = ("time", "features", "action", "pose", "setpoint")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as pretty JSON to ``path`` atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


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
        (_, _, _, flags, method, _, _, _, csize, usize, nlen, xlen) = _LOCAL_HEADER.unpack_from(
            data, pos)
        if method != 0 or flags & 0x08 or csize != usize:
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
        arr = np.frombuffer(member, dtype=np.dtype(m.group(1).decode()), offset=10 + hlen)
        if arr.size != int(np.prod(shape)):
            return None
        out[name.removesuffix(".npy")] = arr.reshape(shape)
        pos = start + csize
    return out or None


def write_episode_file(path: str | Path, ep: Episode) -> Path:
    """Write one episode to ``path`` (``.npz``) atomically."""
    p = Path(path)
    atomic_write_bytes(p, episode_to_npz_bytes(ep))
    return p


def read_episode_file(path: str | Path) -> Episode:
    """Read one episode ``.npz`` written by this module.

    Raises:
        DatasetError: not a valid episode file.
    """
    p = Path(path).absolute()
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise DatasetError("file does not exist", path=str(p)) from None
    except OSError as exc:
        raise DatasetError(f"cannot read file ({exc.strerror})", path=str(p)) from None
    members = _fast_members(data)
    if members is None:  # written by another tool, or damaged: let numpy's reader decide
        try:
            import io

            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                members = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise DatasetError(f"corrupt episode file ({type(exc).__name__}: {exc})",
                               path=str(p)) from None
    if "metadata_json" not in members or "table" not in members:
        raise DatasetError("not a hapticpose episode file (no table/metadata_json)", path=str(p))
    try:
        meta = json.loads(str(members["metadata_json"]))
    except (json.JSONDecodeError, TypeError) as exc:
        raise DatasetError(f"corrupt episode metadata ({exc})", path=str(p)) from None
    table = members["table"]
    if table.dtype.kind != "f":
        raise DatasetError(f"episode table must be float, got {table.dtype}", path=str(p))
    try:
        columns = [(str(k), int(w)) for k, w in meta["columns"]]
        if table.ndim != 2 or table.shape[1] != sum(w for _, w in columns):
            raise DatasetError(f"table shape {table.shape} does not match columns {columns}",
                               path=str(p))
        arrays, start = {}, 0
        for key, width in columns:
            if key not in _WIDTHS or _WIDTHS[key] != width:
                raise DatasetError(f"unknown column block {key!r} of width {width}", path=str(p))
            block = table[:, start:start + width]
            arrays[key] = block[:, 0] if key == "time" else block
            start += width
        missing = [k for k in ("time", "features", "action") if k not in arrays]
        if missing:
            raise DatasetError(f"episode file lacks arrays {missing}", path=str(p))
        return Episode(
            name=meta["name"], object=meta["object"], end_reason=meta.get("end_reason", "unknown"),
            settings=meta.get("settings", {}), source=str(p),
            content_hash=meta.get("content_hash", ""), plan=meta.get("plan"), **arrays,
        )
    except (KeyError, TypeError, AttributeError, ValueError) as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"episode metadata is incomplete ({exc})", path=str(p)) from None


def _safe_filename(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in name.replace("/", "__"))
    return keep[:180] or "episode"


class EpisodeStore:
    """A directory of episode ``.npz`` files with a JSON manifest.

    Layout::

        DIR/manifest.json        {"format", "version", "episodes": [{"file", "name", ...}]}
        DIR/episodes/<name>.npz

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
        """Whether ``path`` is a store directory (has a manifest of this format)."""
        mp = Path(path) / MANIFEST_NAME
        if not mp.is_file():
            return False
        try:
            return json.loads(mp.read_text()).get("format") == STORE_FORMAT
        except (OSError, json.JSONDecodeError, AttributeError):
            return False

    def manifest(self) -> dict[str, Any]:
        """The manifest (an empty one when the store does not exist yet)."""
        if not self.manifest_path.exists():
            return {"format": STORE_FORMAT, "version": STORE_VERSION, "episodes": []}
        try:
            manifest = json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"unreadable manifest ({exc})",
                               path=str(self.manifest_path)) from None
        if manifest.get("format") != STORE_FORMAT:
            raise DatasetError("not a hapticpose episode store", path=str(self.manifest_path))
        if manifest.get("version", 0) > STORE_VERSION:
            raise DatasetError(f"store version {manifest.get('version')} is newer than this "
                               f"hapticpose supports ({STORE_VERSION})",
                               path=str(self.manifest_path))
        return manifest

    def write(self, episodes: Iterable[Episode], *, manifest_every: int = 25,
              on_written: Callable[[Episode], None] | None = None) -> list[Path]:
        """Add episodes (replacing ones of the same name) and rewrite the manifest atomically.

        The manifest is rewritten every ``manifest_every`` episodes and at the end, so a crash
        loses at most the entries of the last few files (their ``.npz`` files stay readable).
        """
        manifest = self.manifest()
        entries = {e["name"]: e for e in manifest["episodes"]}
        written = []
        for i, ep in enumerate(episodes, 1):
            fname = _safe_filename(ep.name) + EPISODE_SUFFIX
            path = write_episode_file(self.episode_dir / fname, ep)
            entry = _episode_metadata(ep)
            entry["file"] = f"episodes/{fname}"
            entries[ep.name] = entry
            written.append(path)
            if i % manifest_every == 0:
                manifest["episodes"] = list(entries.values())
                atomic_write_json(self.manifest_path, manifest)
            if on_written is not None:
                on_written(ep)
        manifest["episodes"] = list(entries.values())
        atomic_write_json(self.manifest_path, manifest)
        return written

    def files(self) -> list[Path]:
        """Episode files listed in the manifest, in manifest order."""
        return [self.root / e["file"] for e in self.manifest()["episodes"]]

    def load(self) -> list[Episode]:
        """Load every episode of the store."""
        return [read_episode_file(p) for p in self.files()]
