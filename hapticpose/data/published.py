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
from hapticpose.data.limits import MAX_ROWS, mib, read_limited


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    """``_codecs.encode`` as Python-3 protocol-2 pickles use it for bytes, limited to latin-1."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode is allowed only for latin-1 text")
    return text.encode("latin1")


def _empty_bytes(*args: Any) -> bytes:
    """``bytes()`` as protocol 0–2 pickles write an empty bytes object (an empty array's data)."""
    if args:
        # bytes(n) would allocate n bytes for a few bytes of pickle.
        raise pickle.UnpicklingError("bytes() is allowed only without arguments")
    return b""


def _safe_dtype(*args: Any) -> np.dtype:
    """``numpy.dtype(...)`` refusing object dtypes (they would carry arbitrary objects)."""
    dtype = np.dtype(*args)
    if dtype.hasobject:
        raise pickle.UnpicklingError(f"dtype {dtype} holds Python objects")
    return dtype


def _shape(shape: Any) -> tuple[int, ...]:
    if isinstance(shape, int):
        shape = (shape,)
    if not isinstance(shape, tuple) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise pickle.UnpicklingError(f"array shape must be a tuple of sizes, got {shape!r}")
    return shape


def _nbytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    n = dtype.itemsize
    for d in shape:
        n *= d
    return n


class _NdarrayType:
    """Stands for ``numpy.ndarray`` in a pickle: only as the type `_reconstruct` builds.

    Calling ``numpy.ndarray(shape)`` from a pickle would allocate an uninitialised array of any
    size from a few bytes of input, so the name resolves to this marker instead.
    """

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise pickle.UnpicklingError("numpy.ndarray may only name the array type, not be called")


_NDARRAY = _NdarrayType()


class _Reconstruct:
    """numpy's ``_reconstruct(ndarray, shape, dtype)`` for one pickle, with an allocation cap.

    numpy's own pickles ask for an empty array and fill it from the file's bytes (``BUILD`` →
    ``ndarray.__setstate__``, which checks the data length against the shape); a bigger request
    than the pickle itself can fill is refused before numpy allocates it.
    """

    def __init__(self, limit: int):
        self.limit = limit

    def __call__(self, subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
        if subtype is not _NDARRAY:
            raise pickle.UnpicklingError("_reconstruct may only build numpy.ndarray")
        dt = _safe_dtype(dtype)
        shape = _shape(shape)
        if _nbytes(shape, dt) > self.limit:
            raise pickle.UnpicklingError(
                f"pickle asks numpy for a {shape} {dt} array ({mib(_nbytes(shape, dt))}), more "
                "than the file holds")
        return np._core.multiarray._reconstruct(np.ndarray, shape, dt)


def _frombuffer(buffer: Any, dtype: Any, shape: Any, order: str) -> np.ndarray:
    """NumPy's protocol-5 ``_frombuffer``: an array over bytes the pickle itself carries."""
    if not isinstance(buffer, (bytes, bytearray)):
        raise pickle.UnpicklingError("_frombuffer needs in-band bytes")
    dt = _safe_dtype(dtype)
    shape = _shape(shape)
    if order not in ("C", "F") or _nbytes(shape, dt) != len(buffer):
        raise pickle.UnpicklingError(f"array of shape {shape} {dt} does not match its "
                                     f"{len(buffer)} bytes of data")
    return np.frombuffer(buffer, dtype=dt).reshape(shape, order=order)


def _scalar(dtype: Any, data: Any = None) -> Any:
    """NumPy's ``scalar(dtype, bytes)``: one value from its raw bytes."""
    dt = _safe_dtype(dtype)
    if isinstance(data, str):  # a Python-2 str, decoded as latin-1 by the unpickler
        data = data.encode("latin1")
    if not isinstance(data, bytes) or len(data) != dt.itemsize:
        raise pickle.UnpicklingError(f"numpy scalar of {dt} needs {dt.itemsize} bytes")
    return np._core.multiarray.scalar(dt, data)


def _allowed_globals(limit: int) -> dict[tuple[str, str], Any]:
    """Globals a published pickle may reference: numpy array reconstruction and nothing else.

    Python-2 numpy pickles name ``numpy.core.multiarray``; numpy 2 moved it to ``numpy._core``.
    Protocols 0–4 build an array with ``_reconstruct`` + ``__setstate__``, protocol 5 with
    ``_frombuffer``; Python 3 writes bytes in protocols 0–2 as ``_codecs.encode(str, "latin1")``
    and an empty one as ``bytes()``.
    """
    reconstruct = _Reconstruct(limit)
    allowed: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): _NDARRAY,
        ("numpy", "dtype"): _safe_dtype,
        ("_codecs", "encode"): _latin1_encode,
        ("__builtin__", "bytes"): _empty_bytes,
        ("builtins", "bytes"): _empty_bytes,
    }
    for core in ("numpy.core", "numpy._core"):
        allowed[(f"{core}.multiarray", "_reconstruct")] = reconstruct
        allowed[(f"{core}.multiarray", "scalar")] = _scalar
        allowed[(f"{core}.numeric", "_frombuffer")] = _frombuffer
    return allowed


#: Columns of the published ``observation`` array.
OBSERVATION_COLUMNS = {
    "x_m": 0, "y_m": 1, "theta_rad": 2, "q1": 3, "q2": 4, "L1": 5, "L2": 6, "F1": 7, "F2": 8,
    "motor_offset_1": 9, "motor_offset_2": 10, "closing_load": 11,
}
_REQUIRED_KEYS = ("observation", "action", "time")
PICKLE_SUFFIXES = (".pickle", ".pkl")

#: What a corrupt or hostile pickle can raise while it is parsed (the C unpickler and numpy's
#: array reconstruction); anything else is a bug and keeps its traceback.
# SystemError / RuntimeError: numpy's array reconstruction given a corrupt state can fail inside
# its C code ("error return without exception set", a dtype without its clear loop)
_PARSE_ERRORS = (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, KeyError,
                 AttributeError, OverflowError, SystemError, RuntimeError)


class _RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the allow-listed numpy globals."""

    def __init__(self, file: io.BytesIO, path: str, size: int):
        super().__init__(file, encoding="latin1")
        self._path = path
        self._allowed = _allowed_globals(max(size, 64))

    def find_class(self, module: str, name: str) -> Any:  # noqa: D102
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refused to load: pickle asks for {module}.{name}, which is not allowed "
                "(only numpy array reconstruction is)", path=self._path) from None

    def persistent_load(self, pid: Any) -> Any:  # noqa: D102
        raise UnsafePickleError("refused to load: pickle uses persistent ids", path=self._path)


def restricted_loads(data: bytes, path: str = "<bytes>") -> Any:
    """Unpickle ``data`` allowing only plain containers, numbers, strings and numpy arrays.

    Any pickle protocol (0–5) is read. An array may not ask for more memory than the pickle
    holds, and no object dtype is built.

    Raises:
        UnsafePickleError: the pickle references any other global (its payload never runs).
        DatasetError: the bytes are not a complete pickle, or ask for too big an array.
    """
    try:
        return _RestrictedUnpickler(io.BytesIO(data), path, len(data)).load()
    except DatasetError:
        raise
    except RecursionError:
        raise DatasetError("not a valid pickle (nesting too deep)", path=path) from None
    except MemoryError:
        # The C unpickler allocates a counted bytes/str before reading it: a corrupt length.
        raise DatasetError("corrupt pickle (a length field asks for more memory than there is)",
                           path=path) from None
    except _PARSE_ERRORS as exc:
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
    if n > MAX_ROWS:
        raise DatasetError(f"episode has {n} rows, more than the limit of {MAX_ROWS}", path=path)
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
    with np.errstate(over="ignore"):   # a position too large for millimetres: refused below
        position_mm = obs[:, [c["x_m"], c["y_m"]]] * 1000.0
    huge = ~np.isfinite(position_mm)
    if huge.any():
        row, col = (int(v) for v in np.argwhere(huge)[0])
        key = ("x_m", "y_m")[col]
        raise DatasetError(f"observation {key} = {obs[row, c[key]]:g} m is out of range (not "
                           f"a finite number of millimetres)", path=path, row=row)
    pose = np.column_stack([position_mm, wrap_angle(obs[:, c["theta_rad"]])])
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
    data = read_limited(p)
    return read_published_bytes(data, p)

