"""Safe loader of the published haptic pose dataset (Python-2 pickles, one episode a file).

Layout: ``rollout_plans/<object>/[<subset>/]plan<k>/transition/states_*.pickle``. Each file is a
dict with ``observation`` (T, 12), ``action`` (T, 2), ``time`` (T, 1), ``target_pos`` (T, 2),
``reason`` and ``success``. Observation columns: 0–1 object x, y (m); 2 θ (rad); 3–4 actuator
angles; 5–6 loads; 7–8 FlX counts; 9–11 session settings (kept as metadata, never features).
"""

from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.data.errors import DatasetError, UnsafePickleError


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    """``_codecs.encode`` as Python-3 protocol-2 pickles use it for bytes, limited to latin-1."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode is allowed only for latin-1 text")
    return text.encode("latin1")


#: Globals a published pickle may reference: numpy array reconstruction and nothing else.
#: Python-2 numpy pickles name ``numpy.core.multiarray``; numpy 2 moved it to ``numpy._core``.
_ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy.core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy", "ndarray"): np.ndarray,
    # Python 3 writes bytes in protocol 2 as _codecs.encode(str, "latin1"); re-saved files use it.
    ("_codecs", "encode"): _latin1_encode,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
}

#: Columns of the published ``observation`` array.
OBSERVATION_COLUMNS = {
    "x_m": 0, "y_m": 1, "theta_rad": 2, "q1": 3, "q2": 4, "L1": 5, "L2": 6, "F1": 7, "F2": 8,
    "motor_offset_1": 9, "motor_offset_2": 10, "closing_load": 11,
}
_REQUIRED_KEYS = ("observation", "action", "time")
PICKLE_SUFFIXES = (".pickle", ".pkl")


class _RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the allow-listed numpy globals."""

    def __init__(self, file: io.BytesIO, path: str):
        super().__init__(file, encoding="latin1")
        self._path = path

    def find_class(self, module: str, name: str) -> Any:  # noqa: D102
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refused to load: pickle asks for {module}.{name}, which is not allowed "
                "(only numpy array reconstruction is)", path=self._path) from None

    def persistent_load(self, pid: Any) -> Any:  # noqa: D102
        raise UnsafePickleError("refused to load: pickle uses persistent ids", path=self._path)


def restricted_loads(data: bytes, path: str = "<bytes>") -> Any:
    """Unpickle ``data`` allowing only plain containers, numbers, strings and numpy arrays.

    Raises:
        UnsafePickleError: the pickle references any other global (its payload never runs).
        DatasetError: the bytes are not a complete pickle.
    """
    try:
        return _RestrictedUnpickler(io.BytesIO(data), path).load()
    except DatasetError:
        raise
    except RecursionError:
        raise DatasetError("not a valid pickle (nesting too deep)", path=path) from None
    except Exception as exc:  # noqa: BLE001 - any parse failure of foreign bytes is bad input
        kind = "truncated or corrupt pickle" if data[:1] == b"\x80" else "not a pickle"
        raise DatasetError(f"{kind} ({type(exc).__name__}: {exc})", path=path) from None


def _array(payload: dict, key: str, path: str, ncols: int) -> np.ndarray:
    value = payload.get(key)
    if not isinstance(value, np.ndarray):
        raise DatasetError(f"key {key!r} must be a numpy array, got {type(value).__name__}",
                           path=path)
    if value.dtype.kind not in "fiu":
        raise DatasetError(f"key {key!r} must be numeric, got dtype {value.dtype}", path=path)
    if value.ndim == 1 and ncols == 1:
        value = value[:, None]
    if value.ndim != 2 or value.shape[1] < ncols:
        raise DatasetError(f"key {key!r} must have shape (T, {ncols}), got {value.shape}",
                           path=path)
    return value.astype(np.float64, copy=False)


def object_and_plan(path: Path) -> tuple[str, str | None]:
    """Object name (folder directly below ``rollout_plans``) and plan folder of a published file."""
    parts = path.parts
    obj = path.parent.name
    if "rollout_plans" in parts:
        i = len(parts) - 1 - parts[::-1].index("rollout_plans")
        if i + 1 < len(parts) - 1:
            obj = parts[i + 1]
    plan = next((p for p in reversed(parts[:-1]) if p.startswith("plan")), None)
    return obj, plan


def episode_from_payload(payload: Any, path: str, content_hash: str, *,
                         object_name: str, plan: str | None, name: str) -> Episode:
    """Turn one unpickled published dict into a validated `Episode`.

    Raises:
        DatasetError: missing keys, wrong shapes, non-finite values, non-increasing time.
    """
    if not isinstance(payload, dict):
        raise DatasetError(f"expected a dict, got {type(payload).__name__}", path=path)
    missing = [k for k in _REQUIRED_KEYS if k not in payload]
    if missing:
        raise DatasetError(f"missing keys {missing}", path=path)
    obs = _array(payload, "observation", path, 12)
    action = _array(payload, "action", path, 2)
    time = _array(payload, "time", path, 1)[:, 0]
    n = obs.shape[0]
    if n == 0:
        raise DatasetError("episode has no rows", path=path)
    for key, arr in (("action", action), ("time", time)):
        if arr.shape[0] != n:
            raise DatasetError(f"key {key!r} has {arr.shape[0]} rows, observation has {n}",
                               path=path)
    bad = ~np.isfinite(obs[:, [0, 1, 2, 9, 10, 11]])  # pose and settings: the features' (3..8)
    if bad.any():                                       # are row problems, gated downstream
        raise DatasetError("observation has a non-finite value", path=path,
                           row=int(np.argwhere(bad)[0][0]))
    setpoint = None
    if isinstance(payload.get("target_pos"), np.ndarray):
        sp = _array(payload, "target_pos", path, 2)
        setpoint = sp[:, :2] if sp.shape[0] == n else None
    reason = payload.get("reason", "unknown")
    reason = reason if isinstance(reason, str) and reason in ("drop", "load", "ok") else "unknown"
    c = OBSERVATION_COLUMNS
    pose = np.column_stack([obs[:, c["x_m"]] * 1000.0, obs[:, c["y_m"]] * 1000.0,
                            wrap_angle(obs[:, c["theta_rad"]])])
    settings = {k: float(obs[0, c[k]]) for k in ("motor_offset_1", "motor_offset_2",
                                                  "closing_load")}
    return Episode(
        name=name, object=object_name, time=time - time[0], features=obs[:, 3:9],
        action=action[:, :2], pose=pose, end_reason=reason, settings=settings, source=path,
        content_hash=content_hash, plan=plan, setpoint=setpoint,
    )


def read_published_bytes(data: bytes, path: str | Path, *, root: Path | None = None) -> Episode:
    """Parse the bytes of one published pickle into an `Episode` (no file system access)."""
    p = Path(path)
    obj, plan = object_and_plan(p)
    name = f"{obj}/{plan}/{p.stem}" if plan else f"{obj}/{p.stem}"
    payload = restricted_loads(data, str(path))
    return episode_from_payload(payload, str(path), hashlib.sha256(data).hexdigest(),
                                object_name=obj, plan=plan, name=name)


def read_published_file(path: str | Path) -> Episode:
    """Read and validate one published episode file.

    Raises:
        DatasetError: the file is missing, unreadable, unsafe, or not a valid episode.
    """
    p = Path(path).absolute()
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise DatasetError(f"cannot read file ({exc.strerror})", path=str(p)) from None
    return read_published_bytes(data, p)
