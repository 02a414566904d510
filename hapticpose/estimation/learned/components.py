"""One learned component on disk: ``component.json`` + ``weights.safetensors``, checked at load.

A component directory holds exactly those two files. ``component.json`` follows
`schema.ComponentManifest` (and its ``config`` the schema of its role and backend); the weights
file's sha256 is in it. At load every floating array must be finite, every scale (an array whose
name ends in ``scale``, and ``calibration``) > 0, every ``columns`` array the feature set's
columns, and every ``*mean`` the shape of its ``*scale``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.features import FeatureSet, feature_set
from hapticpose.errors import HapticposeError
from hapticpose.estimation.learned import schema

COMPONENT_MANIFEST = "component.json"
WEIGHTS_FILE = "weights.safetensors"
#: Largest JSON file a model set may hold (a manifest is ~20 KB): read no more than this.
MAX_JSON_BYTES = 16 * 2 ** 20


class ModelFileError(HapticposeError):
    """A saved model directory is missing, corrupted, or does not match what is asked for."""


def weights_misfit(exc: BaseException) -> str:
    """One line saying why weights did not load.

    Torch's ``load_state_dict`` puts the reason (a size mismatch, missing or unexpected keys) on
    the lines after its header, so the first of those is kept beside it.
    """
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    return lines[0] if len(lines) == 1 else f"{lines[0].rstrip(':')}: {lines[1]}"


def feature_set_entry(fs: FeatureSet) -> dict[str, Any]:
    """The JSON form of a feature set."""
    return {"number": fs.number, "name": fs.name, "columns": list(fs.columns),
            "glance": fs.glance}


def component_json(role: str, backend: str, fs: FeatureSet | None, window: int, config: dict,
                   blob: bytes) -> dict[str, Any]:
    """The ``component.json`` of a component, validated (a save bug fails here, not at load)."""
    config = json.loads(json.dumps(config))       # validated as it will be read back
    data = {
        "format": schema.COMPONENT_FORMAT, "version": schema.FORMAT_VERSION,
        "role": role, "backend": backend, "layout": "batched", "window": int(window),
        "feature_set": None if fs is None else feature_set_entry(fs),
        "config": config,
        "weights": {"file": WEIGHTS_FILE, "sha256": hashlib.sha256(blob).hexdigest()},
    }
    schema.validate(schema.ComponentManifest, data, f"{role} component")
    schema.validate(schema.CONFIG_SCHEMAS[(role, backend)], config, f"{role} component config")
    return data


def save_component(directory: Path, role: str, backend: str, fs: FeatureSet | None,
                   window: int, config: dict, arrays: dict[str, np.ndarray]) -> None:
    """Write one model component: JSON manifest + safetensors weights (+ their sha256)."""
    from safetensors.numpy import save

    from hapticpose.data.store import atomic_write_bytes, atomic_write_json

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    blob = save({k: np.ascontiguousarray(v) for k, v in arrays.items()})
    manifest = component_json(role, backend, fs, window, config, blob)
    atomic_write_bytes(directory / WEIGHTS_FILE, blob)
    atomic_write_json(directory / COMPONENT_MANIFEST, manifest)


def read_json(path: Path) -> Any:
    """Parse a JSON file of a model set (size-capped), errors as one `ModelFileError` line."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_JSON_BYTES + 1)
    except FileNotFoundError:
        raise ModelFileError(f"{path}: missing") from None
    except OSError as exc:
        raise ModelFileError(f"{path}: unreadable ({exc.strerror})") from None
    if len(raw) > MAX_JSON_BYTES:
        raise ModelFileError(f"{path}: larger than {MAX_JSON_BYTES // 2 ** 20} MB, not a "
                             f"model-set JSON file")
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ModelFileError(f"{path}: not valid JSON ({exc})") from None


def parse_component(data: Any, blob: bytes, directory: Path, role: str,
                    backend: str | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """Validate a component's parsed JSON and weights bytes; returns ``(manifest, arrays)``.

    ``manifest["config"]`` is returned as validated by its schema (every key present).

    Raises:
        ModelFileError: wrong role/backend, schema violation, weights hash mismatch, unreadable
            safetensors, or an array that fails the value checks.
    """
    from safetensors.numpy import load

    mpath = Path(directory) / COMPONENT_MANIFEST
    if isinstance(data, dict) and "version" not in data:
        raise ModelFileError(f"{mpath}: a version-1 component (no 'version' key); it is read "
                             f"as part of its model set (`hapticpose models upgrade`)")
    if isinstance(data, dict) and data.get("role") != role:
        raise ModelFileError(f"{mpath}: expected a {role} model, found {data.get('role')!r}")
    try:
        man = schema.validate(schema.ComponentManifest, data, str(mpath))
        if backend is not None and man.backend != backend:
            raise ValueError(f"{mpath}: a {man.backend!r} {role} model, not {backend!r}")
        config = schema.validate(schema.CONFIG_SCHEMAS[(role, man.backend)], man.config,
                                 f"{mpath} config").model_dump()
    except ValueError as exc:
        raise ModelFileError(str(exc)) from None
    wpath = Path(directory) / man.weights.file
    if hashlib.sha256(blob).hexdigest() != man.weights.sha256:
        raise ModelFileError(f"{wpath}: corrupted (sha256 does not match the manifest)")
    try:
        arrays = load(blob)
    except Exception as exc:  # safetensors raises its own error types
        raise ModelFileError(f"{wpath}: unreadable safetensors ({exc})") from None
    manifest = man.model_dump()
    manifest["config"] = config
    fs = None if man.feature_set is None else component_feature_set(manifest, Path(directory))
    check_arrays(arrays, wpath, tuple(fs.columns) if fs is not None else tuple(range(6)))
    return manifest, arrays


def read_component(directory: Path, role: str, backend: str | None = None
                   ) -> tuple[dict, dict[str, np.ndarray]]:
    """Read and verify one component written by `save_component`.

    Args:
        directory: the component directory.
        role: the role it must have (``observation``, ``transition``, ...).
        backend: when given, the backend it must have been written by.

    Raises:
        ModelFileError: missing/unparsable manifest, wrong role or backend, missing or
            corrupted weights, values that fail the checks.
    """
    directory = Path(directory)
    mpath = directory / COMPONENT_MANIFEST
    if not mpath.is_file():
        raise ModelFileError(f"{mpath}: missing (not a saved {role} model)")
    data = read_json(mpath)
    wpath = directory / WEIGHTS_FILE
    if not wpath.is_file():
        raise ModelFileError(f"{wpath}: missing weights file")
    return parse_component(data, wpath.read_bytes(), directory, role, backend)


def load_component(cls: Any, directory: Path, role: str, backend: str | None = None) -> Any:
    """``cls.from_component(...)`` of the component at ``directory`` (`read_component` checks)."""
    manifest, arrays = read_component(Path(directory), role, backend)
    return cls.from_component(manifest, arrays, Path(directory))


class SavedComponent:
    """``save`` / ``load`` / ``from_component`` of a learned model stored as one component.

    A subclass sets `role` (and `what`, for the error message) and implements `_component`
    (what to write) and `_from_arrays` (the model from checked arrays); any missing key, wrong
    shape or bad value while building becomes one `ModelFileError` line naming the directory.
    """

    role: str = ""
    backend: str = ""
    #: What the arrays are, in the load error ("weights", "GP arrays").
    what: str = "weights"
    #: Whether `load` insists on the class's own backend.
    load_checks_backend: bool = False
    info: dict

    def _component(self) -> tuple[FeatureSet | None, int, dict, dict[str, np.ndarray]]:
        """``(feature set or None, window, config, arrays)`` to write."""
        raise NotImplementedError

    @classmethod
    def _from_arrays(cls, fs: FeatureSet | None, manifest: dict, arrays: dict[str, np.ndarray]
                     ) -> Any:
        """The model from a checked component and its feature set (may raise KeyError etc.)."""
        raise NotImplementedError

    def save(self, directory: Path) -> None:
        """Write the component directory (JSON manifest + safetensors weights)."""
        fs, window, config, arrays = self._component()
        save_component(Path(directory), self.role, self.backend, fs, window, config, arrays)

    @classmethod
    def load(cls, directory: Path) -> Any:
        """Read a component directory written by `save`."""
        return load_component(cls, directory, cls.role,
                              cls.backend if cls.load_checks_backend else None)

    @classmethod
    def from_component(cls, manifest: dict, arrays: dict[str, np.ndarray], directory: Path
                       ) -> Any:
        """Build the model from a component checked by `parse_component`."""
        fs = None if manifest.get("feature_set") is None else \
            component_feature_set(manifest, Path(directory))
        try:
            model = cls._from_arrays(fs, manifest, arrays)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ModelFileError(f"{directory}: {cls.role} {cls.what} do not fit the manifest "
                                 f"({weights_misfit(exc)})") from None
        model.info = manifest["config"].get("info", {})
        return model


def set_float_arrays(model: Any, arrays: dict[str, np.ndarray], names: tuple[str, ...]) -> None:
    """``model.<name> = arrays[name]`` as float64 for each of ``names``."""
    for name in names:
        setattr(model, name, np.asarray(arrays[name], np.float64))


def module_arrays(module: Any, prefix: str = "net.") -> dict[str, np.ndarray]:
    """A torch module's state dict as numpy arrays under ``prefix``."""
    return {f"{prefix}{k}": v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def module_state(arrays: dict[str, np.ndarray], prefix: str = "net.") -> dict[str, Any]:
    """The torch state dict stored under ``prefix`` (inverse of `module_arrays`)."""
    import torch

    return {k[len(prefix):]: torch.as_tensor(v) for k, v in arrays.items()
            if k.startswith(prefix)}


def component_feature_set(manifest: dict, path: Path) -> FeatureSet:
    """The feature set a component manifest names, checked against the known sets."""
    entry = manifest.get("feature_set")
    try:
        fs = feature_set(int(entry["number"]))
    except (KeyError, TypeError, ValueError):
        raise ModelFileError(f"{path}: manifest has no valid feature_set") from None
    if list(fs.columns) != list(entry.get("columns", [])) or fs.glance != entry.get("glance"):
        raise ModelFileError(f"{path}: feature set {fs.number} columns/glance differ from this "
                             f"version of hapticpose")
    return fs


def _is_scale(name: str) -> bool:
    last = name.rsplit(".", 1)[-1]
    return last.endswith("scale") or last == "calibration"


def check_arrays(arrays: dict[str, np.ndarray], path: Path, columns: tuple[int, ...]) -> None:
    """Value checks of a component's arrays (see the module docstring).

    Raises:
        ModelFileError: naming the file and the array.
    """
    for name, arr in arrays.items():
        if arr.dtype.kind == "f":
            if not np.isfinite(arr).all():
                raise ModelFileError(f"{path}: array {name!r} has a non-finite value")
            if _is_scale(name) and not (arr > 0).all():
                raise ModelFileError(f"{path}: array {name!r} has a value ≤ 0 (a scale must "
                                     f"be > 0)")
        elif name.rsplit(".", 1)[-1].endswith("columns"):
            if arr.ndim != 1 or [int(c) for c in arr] != list(columns):
                raise ModelFileError(f"{path}: array {name!r} selects columns "
                                     f"{arr.tolist()}, the feature set has {list(columns)}")
        elif arr.dtype.kind not in "iub":
            raise ModelFileError(f"{path}: array {name!r} has dtype {arr.dtype}")
        if name.endswith("mean"):
            partner = name[:-4] + "scale"
            if partner in arrays and arrays[partner].shape != arr.shape:
                raise ModelFileError(f"{path}: arrays {name!r} {arr.shape} and {partner!r} "
                                     f"{arrays[partner].shape} differ in shape")
