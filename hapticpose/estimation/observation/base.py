"""`WindowObservationModel`: the machinery shared by every Γ backend (windows, glance, saving)."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.data.features import FeatureSet
from hapticpose.estimation.base import ObservationModel

# Re-exported: the component I/O lived here before the move to `learned`.
from hapticpose.estimation.learned.components import (  # noqa: F401
    COMPONENT_MANIFEST,
    ModelFileError,
    component_feature_set,
    parse_component,
    read_component,
    save_component,
    weights_misfit,
)
from hapticpose.estimation.observation.windows import (
    ModelInputError,
    check_array,
    make_windows,
    pose_targets,
)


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
        return pose_targets(pose, glance)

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

    #: Whether `predict_with_theta_spread` gives θ's own spread (a Γ that regresses θ on the
    #: unit circle); the others cannot say how sure they are of θ.
    has_theta_spread = False

    def predict_with_theta_spread(self, windows: np.ndarray, glance: np.ndarray | None = None,
                                  start: np.ndarray | None = None
                                  ) -> tuple[np.ndarray, np.ndarray]:
        """`predict_checked`'s (N, 3) poses and (N,) θ variances [rad²] Γ's output implies.

        Raises:
            NotImplementedError: this backend has no such variance (`has_theta_spread`).
        """
        raise NotImplementedError(f"the {type(self).__name__} observation model does not "
                                  f"give θ's spread")

    #: Whether `member_position_spread` can say how far Γ's members disagree (an ensemble).
    has_member_spread = False

    def member_position_spread(self, windows: np.ndarray, glance: np.ndarray | None = None,
                               start: np.ndarray | None = None) -> np.ndarray:
        """(N,) how far Γ's members disagree on the position of checked windows [mm].

        Raises:
            NotImplementedError: this backend is not an ensemble (`has_member_spread`).
        """
        raise NotImplementedError(f"the {type(self).__name__} observation model has no "
                                  f"members to disagree")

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


def load_observation(directory: Path) -> WindowObservationModel:
    """Load any saved observation model (the backend is read from its manifest)."""
    manifest, arrays = read_component(Path(directory), "observation")
    return observation_from_component(manifest, arrays, Path(directory))


def observation_from_component(manifest: dict, arrays: dict[str, np.ndarray], directory: Path
                               ) -> WindowObservationModel:
    """Build Γ from a component checked by `parse_component`."""
    from hapticpose.estimation.observation import BACKENDS

    backend = manifest["backend"]
    if backend not in BACKENDS:
        raise ModelFileError(f"{directory}: unknown observation backend {backend!r}")
    fs = component_feature_set(manifest, Path(directory))
    try:
        return BACKENDS[backend]._from_state(fs, int(manifest["window"]), manifest["config"],
                                             arrays)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"{directory}: weights do not fit the manifest "
                             f"({weights_misfit(exc)})") from None
