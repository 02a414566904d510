"""`WindowObservationModel`: the machinery shared by every Γ backend (windows, glance, saving)."""

from __future__ import annotations

import abc
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.data.features import FeatureSet, feature_set
from hapticpose.errors import HapticposeError
from hapticpose.estimation.base import ObservationModel
from hapticpose.estimation.observation.windows import ModelInputError, check_array, make_windows

COMPONENT_MANIFEST = "component.json"


class ModelFileError(HapticposeError):
    """A saved model directory is missing, corrupted, or does not match what is asked for."""


class WindowObservationModel(ObservationModel):
    """Γ over causal windows of w rows of the raw (T, 6) features, optionally with the glance.

    Subclasses implement `_fit`, `predict_windows`, `_state` and `_from_state`.

    Attributes:
        feature_set: which columns (and whether the glance) are used.
        window: w, rows per window (the episode start is padded by repeating row 0).
    """

    backend: str = ""

    def __init__(self, feature_set: FeatureSet, window: int = 5):
        if window < 1:
            raise ValueError(f"window must be ≥ 1, got {window}")
        self.feature_set = feature_set
        self.window = int(window)
        self.info: dict[str, Any] = {}

    # --- training -----------------------------------------------------------------------------
    def fit(self, episodes: Sequence[Episode], *, seed: int = 0,
            validation: Sequence[Episode] | None = None, progress: bool = False
            ) -> WindowObservationModel:
        """Train on ``episodes`` (with true poses); ``validation`` drives early stopping."""
        for ep in list(episodes) + list(validation or []):
            if ep.pose is None:
                raise ModelInputError(f"episode {ep.name} has no true pose; cannot train on it")
        if not episodes:
            raise ModelInputError("no training episodes")
        self._fit(list(episodes), list(validation or []), seed, progress)
        return self

    @abc.abstractmethod
    def _fit(self, episodes: list[Episode], validation: list[Episode], seed: int,
             progress: bool) -> None:
        """Backend training."""

    @staticmethod
    def _targets(pose: np.ndarray, glance: np.ndarray | None) -> np.ndarray:
        """What Γ learns: the (N, 3) pose, or with a glance the pose relative to it (θ wrapped)."""
        if glance is None:
            return pose
        rel = pose - glance
        rel[:, 2] = wrap_angle(rel[:, 2])
        return rel

    # --- prediction ---------------------------------------------------------------------------
    @abc.abstractmethod
    def predict_windows(self, windows: np.ndarray, glance: np.ndarray | None = None,
                        start: np.ndarray | None = None) -> np.ndarray:
        """Poses of a batch of windows.

        Args:
            windows: (N, w, 6) raw features, oldest row first.
            glance: (N, 3) pose of row 0 of each window's episode (glance sets only).
            start: (N, 6) first feature row of each window's episode; required when
                `needs_start`, ignored otherwise.

        Returns:
            (N, 3) ``[x_mm, y_mm, θ_rad]``.
        """

    def check_inputs(self, windows: np.ndarray, glance: np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray | None]:
        """Validate ``windows`` (N, w, 6) and ``glance`` (N, 3) against this model."""
        windows = check_array("windows", windows, (None, self.window, 6))
        if self.feature_set.glance:
            if glance is None:
                raise ModelInputError(f"feature set {self.feature_set.number} "
                                      f"({self.feature_set.name}) needs the initial glance")
            glance = check_array("glance", glance, (windows.shape[0], 3))
        else:
            glance = None
        return windows, glance

    def predict_checked(self, windows: np.ndarray, glance: np.ndarray | None = None,
                        start: np.ndarray | None = None) -> np.ndarray:
        """`predict_windows` for inputs the caller has already checked like `check_inputs`.

        The default checks again; backends whose checks cost per call (the online filters call
        this every step) skip them.
        """
        return self.predict_windows(windows, glance, start)

    def predict(self, features: np.ndarray, glance: np.ndarray | None = None) -> np.ndarray:
        """Causal poses of one episode: (T, 6) features [+ (3,) glance] → (T, 3)."""
        features = check_array("features", features, (None, 6))
        g = None
        if self.feature_set.glance:
            if glance is None:
                raise ModelInputError(f"feature set {self.feature_set.number} needs the glance")
            g = np.repeat(check_array("glance", glance, (3,))[None], features.shape[0], axis=0)
        return self.predict_windows(make_windows(features, self.window), g,
                                    **self._episode_inputs(features))

    def _episode_inputs(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """Extra per-window inputs taken from the whole (T, 6) episode (none by default)."""
        return {}

    def torch_predict(self, windows, glance=None, start=None):  # noqa: ANN001, ANN201
        """Torch form of `predict_windows`: (B, w, 6) [+ (B, 3)] [+ (B, 6)] → (B, 3), no grad.

        The default goes through numpy; neural backends override it with the network itself.
        """
        import torch

        g = None if glance is None else glance.detach().double().cpu().numpy()
        s = None if start is None else start.detach().double().cpu().numpy()
        out = self.predict_windows(windows.detach().double().cpu().numpy(), g, s)
        return torch.as_tensor(out, dtype=windows.dtype)

    # --- persistence --------------------------------------------------------------------------
    @abc.abstractmethod
    def _state(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(JSON config, named arrays) that fully describe the trained model."""

    @classmethod
    @abc.abstractmethod
    def _from_state(cls, fs: FeatureSet, window: int, config: dict,
                    arrays: dict[str, np.ndarray]) -> WindowObservationModel:
        """Inverse of `_state`."""

    def save(self, directory: Path) -> None:
        """Write ``component.json`` and ``weights.safetensors`` into ``directory``."""
        config, arrays = self._state()
        save_component(Path(directory), "observation", self.backend, self.feature_set,
                       self.window, config | {"info": self.info}, arrays)


# --- component files (shared by observation, critic, transition and motion models) -----------

def save_component(directory: Path, role: str, backend: str, fs: FeatureSet | None,
                   window: int, config: dict, arrays: dict[str, np.ndarray]) -> None:
    """Write one model component: JSON manifest + safetensors weights (+ their sha256)."""
    import hashlib

    from safetensors.numpy import save

    from hapticpose.data.store import atomic_write_bytes, atomic_write_json

    directory.mkdir(parents=True, exist_ok=True)
    blob = save({k: np.ascontiguousarray(v) for k, v in arrays.items()})
    atomic_write_bytes(directory / "weights.safetensors", blob)
    manifest = {
        "role": role, "backend": backend, "window": int(window),
        "feature_set": None if fs is None else {"number": fs.number, "name": fs.name,
                                                "columns": list(fs.columns),
                                                "glance": fs.glance},
        "config": config,
        "weights": {"file": "weights.safetensors",
                    "sha256": hashlib.sha256(blob).hexdigest()},
    }
    atomic_write_json(directory / COMPONENT_MANIFEST, manifest)


def read_component(directory: Path, role: str, backend: str | None = None
                   ) -> tuple[dict, dict[str, np.ndarray]]:
    """Read and verify one component written by `save_component`.

    Args:
        directory: the component directory.
        role: the role it must have (``observation``, ``transition``, ...).
        backend: when given, the backend it must have been written by.

    Raises:
        ModelFileError: missing/unparsable manifest, wrong role or backend, missing or
            corrupted weights.
    """
    import hashlib

    from safetensors.numpy import load

    directory = Path(directory)
    mpath = directory / COMPONENT_MANIFEST
    if not mpath.is_file():
        raise ModelFileError(f"{mpath}: missing (not a saved {role} model)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{mpath}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("role") != role:
        raise ModelFileError(f"{mpath}: expected a {role} model, found "
                             f"{manifest.get('role') if isinstance(manifest, dict) else '?'}")
    if backend is not None and manifest.get("backend") != backend:
        raise ModelFileError(f"{directory}: a {manifest.get('backend')!r} {role} model, "
                             f"not {backend!r}")
    try:
        wname = manifest["weights"]["file"]
        want = manifest["weights"]["sha256"]
    except (KeyError, TypeError):
        raise ModelFileError(f"{mpath}: no 'weights' entry") from None
    wpath = directory / wname
    if not wpath.is_file():
        raise ModelFileError(f"{wpath}: missing weights file")
    blob = wpath.read_bytes()
    if hashlib.sha256(blob).hexdigest() != want:
        raise ModelFileError(f"{wpath}: corrupted (sha256 does not match the manifest)")
    try:
        arrays = load(blob)
    except Exception as exc:  # safetensors raises its own error types
        raise ModelFileError(f"{wpath}: unreadable safetensors ({exc})") from None
    return manifest, arrays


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


def load_observation(directory: Path) -> WindowObservationModel:
    """Load any saved observation model (the backend is read from its manifest)."""
    from hapticpose.estimation.observation import BACKENDS

    manifest, arrays = read_component(Path(directory), "observation")
    backend = manifest.get("backend")
    if backend not in BACKENDS:
        raise ModelFileError(f"{directory}: unknown observation backend {backend!r}")
    fs = component_feature_set(manifest, Path(directory))
    try:
        return BACKENDS[backend]._from_state(fs, int(manifest["window"]), manifest["config"],
                                             arrays)
    except (KeyError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"{directory}: weights do not fit the manifest ({exc})") from None
