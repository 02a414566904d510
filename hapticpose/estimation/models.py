"""`ModelSet`: the trained bundle (Γ, critic, transition, motion prior) that estimators consume.

Saved as a directory (see `ModelSet.save`)::

    DIR/manifest.json                 format, version, feature set, window, history, training
                                      data content hashes per split role, metrics, timings
    DIR/observation/component.json    + weights.safetensors   (Γ)
    DIR/critic/component.json         + weights.safetensors   (C → R_t)
    DIR/transition/component.json     + weights.safetensors   (feature-space f)
    DIR/motion/component.json         + weights.safetensors   (pose motion prior, odometry form)

Nothing is pickled; every weights file's sha256 is checked on load.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hapticpose.data.features import FeatureSet, feature_set
from hapticpose.data.store import atomic_write_json
from hapticpose.estimation.base import TransitionModel
from hapticpose.estimation.critic.nll import NLLCritic, diag_cov
from hapticpose.estimation.motion import (
    GammaDifferenceMotion,
    MotionPrior,
    OdometryMotionPrior,
)
from hapticpose.estimation.observation.base import (
    ModelFileError,
    WindowObservationModel,
    load_observation,
)
from hapticpose.estimation.observation.windows import ModelInputError, check_array
from hapticpose.estimation.transition import load_transition

MODELSET_FORMAT = "hapticpose-modelset"
MODELSET_VERSION = 1
MANIFEST_NAME = "manifest.json"
CALIBRATION_NAME = "calibration.json"
ENVELOPE_NAME = "envelope.json"


class ModelSet:
    """Observation model, critic, transition model and motion prior trained together.

    Attributes:
        feature_set: the feature combination (glance when set 8/9).
        window: observation window w.
        history: transition history k.
        observation: Γ.
        critic: C (R_t).
        transition: f in feature space.
        motion_prior: the pose motion prior (`OdometryMotionPrior` or `GammaDifferenceMotion`).
        manifest: the saved manifest (training data hashes per role, metrics, versions).
        calibration: the estimators' fusion parameters fitted on this set's own validation role
            (JSON-able dict, saved as ``calibration.json``), or None for an uncalibrated set.
        envelope: the training range of every feature (JSON-able dict, saved as
            ``envelope.json``), used to gate samples far outside it, or None.
    """

    def __init__(self, feature_set: FeatureSet, window: int, history: int,
                 observation: WindowObservationModel, critic: NLLCritic,
                 transition: TransitionModel, motion_prior: MotionPrior,
                 manifest: dict[str, Any] | None = None,
                 calibration: dict[str, Any] | None = None,
                 envelope: dict[str, Any] | None = None):
        if observation.window != window or critic.window != window:
            raise ValueError("observation, critic and ModelSet windows differ")
        if transition.history != history:
            raise ValueError("transition history differs from the ModelSet's")
        if motion_prior.rows > window + 1:
            raise ValueError(f"the motion prior needs {motion_prior.rows} rows, more than w+1")
        self.feature_set = feature_set
        self.window = int(window)
        self.history = int(history)
        self.observation = observation
        self.critic = critic
        self.transition = transition
        self.motion_prior = motion_prior
        self.manifest = dict(manifest or {})
        self.calibration = calibration
        self.envelope = envelope

    # --- helpers ------------------------------------------------------------------------------
    def _glance(self, glance: np.ndarray | None, n: int) -> np.ndarray | None:
        if not self.feature_set.glance:
            return None
        if glance is None:
            raise ModelInputError(f"these models use feature set {self.feature_set.number} "
                                  f"({self.feature_set.name}): the initial glance is required")
        g = check_array("glance", glance, (3,))
        return g[None] if n == 1 else np.repeat(g[None], n, axis=0)

    def _start(self, start: np.ndarray | None, n: int) -> dict[str, np.ndarray]:
        """``{"start": (n, 6)}`` for a Γ with inputs relative to the episode start, else ``{}``."""
        if not self.observation.needs_start:
            return {}
        if start is None:
            raise ModelInputError("these models take the actuator angles relative to the "
                                  "episode's first row: pass start, that (6,) feature row")
        start = check_array("start", start, (6,))[None]
        return {"start": start if n == 1 else np.repeat(start, n, axis=0)}

    # --- batch, one episode -------------------------------------------------------------------
    def measure(self, features: np.ndarray, glance: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Causal measurements of one episode.

        Args:
            features: (T, 6) raw features.
            glance: (3,) true pose of row 0 (required for glance sets, ignored otherwise).

        Returns:
            ``(z (T, 3) [x_mm, y_mm, θ_rad], R (T, 3, 3) [mm², mm², rad²])``; row t uses rows ≤ t.
        """
        from hapticpose.estimation.observation.windows import make_windows

        features = check_array("features", features, (None, 6))
        windows = make_windows(features, self.window)
        g = self._glance(glance, features.shape[0])
        z = self.observation.predict_windows(windows, g, **self._start(features[0],
                                                                       features.shape[0]))
        return z, diag_cov(self.critic.sigma_windows(windows, g))

    def motion(self, features: np.ndarray, action: np.ndarray,
               glance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pose motion prior of one episode.

        Args:
            features: (T, 6).
            action: (T, 2); ``action[t]`` moves the hand from row t to row t+1.
            glance: as `measure` (used only by the Γ-difference form).

        Returns:
            ``(delta (T−1, 3), Q (T−1, 3, 3))``: delta[t] ≈ s_{t+1} − s_t in the world frame
            [dx_mm, dy_mm, dθ_rad] (θ wrapped), using rows ≤ t+1 only.
        """
        features = check_array("features", features, (None, 6))
        action = check_array("action", action, (features.shape[0], 2))
        g = None
        if self.feature_set.glance and isinstance(self.motion_prior, GammaDifferenceMotion):
            g = check_array("glance", glance, (3,)) if glance is not None else None
            if g is None:
                raise ModelInputError("the initial glance is required by these models")
        delta, var = self.motion_prior.motion(features, action, g)
        return delta, diag_cov(np.sqrt(var))

    # --- online, one step ---------------------------------------------------------------------
    def measure_window(self, window: np.ndarray, glance: np.ndarray | None = None,
                       start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(w, 6) last rows (oldest first, start padded with row 0) → (z (3,), R (3, 3)).

        ``start``: the episode's first (6,) feature row, required when Γ takes inputs relative
        to it (``observation.needs_start``).
        """
        windows = check_array("window", window, (self.window, 6))[None]
        g = self._glance(glance, 1)
        # checked once here, not again by Γ and the critic (this runs every filter step)
        z = self.observation.predict_checked(windows, g, **self._start(start, 1))[0]
        return z, diag_cov(self.critic._sigma(windows, g))[0]

    def motion_step(self, window_prev: np.ndarray, features_now: np.ndarray,
                    action: np.ndarray, glance: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """One motion step: (w, 6) rows up to t, (6,) row t+1, (2,) a_t → (delta (3,), Q (3, 3))."""
        window_prev = check_array("window_prev", window_prev, (self.window, 6))
        now = check_array("features_now", features_now, (6,))
        action = check_array("action", action, (2,))
        rows = np.concatenate((window_prev[self.window + 1 - self.motion_prior.rows:],
                               now[None]))
        g = None
        if isinstance(self.motion_prior, GammaDifferenceMotion):
            g = self._glance(glance, 1)
        delta, var = self.motion_prior._calibrated(rows[None], action[None], g)
        return delta[0], diag_cov(np.sqrt(var))[0]

    # --- torch, batched, no grad --------------------------------------------------------------
    def torch_transition(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, k+1, 6), (B, 2) → (B, 6) mean x_{t+1} − x_t."""
        _check_torch(history, (None, self.history + 1, 6), "history")
        return self.transition.torch_predict(history, action)[0]

    def torch_transition_std(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, k+1, 6), (B, 2) → (B, 6) std of x_{t+1} − x_t (ensemble + aleatoric)."""
        _check_torch(history, (None, self.history + 1, 6), "history")
        return torch.sqrt(self.transition.torch_predict(history, action)[1])

    def torch_observe(self, window: torch.Tensor, glance: torch.Tensor | None = None,
                      start: torch.Tensor | None = None) -> torch.Tensor:
        """Γ on (B, w, 6) windows [+ (B, 3) glance] [+ (B, 6) episode start rows] → (B, 3)."""
        _check_torch(window, (None, self.window, 6), "window")
        if self.feature_set.glance and glance is None:
            raise ModelInputError("these models need the glance: pass glance (B, 3)")
        g = glance if self.feature_set.glance else None
        return self.observation.torch_predict(window, g, start)

    def torch_critic_sigma(self, window: torch.Tensor, glance: torch.Tensor | None = None
                           ) -> torch.Tensor:
        """Per-axis σ (mm, mm, rad) of Γ on (B, w, 6) windows → (B, 3)."""
        _check_torch(window, (None, self.window, 6), "window")
        if self.feature_set.glance and glance is None:
            raise ModelInputError("these models need the glance: pass glance (B, 3)")
        return self.critic.torch_sigma(window, glance if self.feature_set.glance else None)

    # --- persistence --------------------------------------------------------------------------
    def save(self, directory: str | Path) -> None:
        """Write the model set to ``directory`` (created; existing components replaced)."""
        import importlib.metadata

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.observation.save(d / "observation")
        self.critic.save(d / "critic")
        self.transition.save(d / "transition")
        motion_entry: dict[str, Any] = {"form": self.motion_prior.form,
                                        "calibration": self.motion_prior.calibration.tolist()}
        if isinstance(self.motion_prior, OdometryMotionPrior):
            self.motion_prior.save(d / "motion")
        else:
            motion_entry["base_var"] = self.motion_prior.base_var.tolist()
        manifest = dict(self.manifest)
        manifest.update({
            "format": MODELSET_FORMAT, "version": MODELSET_VERSION,
            "hapticpose_version": importlib.metadata.version("hapticpose"),
            "torch_version": torch.__version__,
            "feature_set": {"number": self.feature_set.number, "name": self.feature_set.name,
                            "columns": list(self.feature_set.columns),
                            "glance": self.feature_set.glance},
            "window": self.window, "history": self.history,
            "observation": self.observation.backend, "transition": self.transition.backend,
            "motion_prior": motion_entry,
        })
        self.manifest = manifest
        for name, value in ((CALIBRATION_NAME, self.calibration), (ENVELOPE_NAME, self.envelope)):
            if value is not None:
                atomic_write_json(d / name, value)
            elif (d / name).exists():
                (d / name).unlink()
        atomic_write_json(d / MANIFEST_NAME, manifest)

    @classmethod
    def load(cls, directory: str | Path) -> ModelSet:
        """Load a model set written by `save`.

        Raises:
            ModelFileError: missing or corrupted files, unknown format/version, or components
                whose feature set / window disagree with the manifest.
        """
        d = Path(directory)
        mpath = d / MANIFEST_NAME
        if not d.is_dir():
            raise ModelFileError(f"{d}: not a directory (expected a model set from "
                                 f"`hapticpose train`)")
        if not mpath.is_file():
            raise ModelFileError(f"{mpath}: missing (not a model set from `hapticpose train`)")
        try:
            manifest = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ModelFileError(f"{mpath}: not valid JSON ({exc})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != MODELSET_FORMAT:
            raise ModelFileError(f"{mpath}: not a hapticpose model set manifest")
        if manifest.get("version") != MODELSET_VERSION:
            raise ModelFileError(f"{mpath}: model set version {manifest.get('version')!r}; "
                                 f"this hapticpose reads version {MODELSET_VERSION}")
        try:
            fs = feature_set(int(manifest["feature_set"]["number"]))
            window, history = int(manifest["window"]), int(manifest["history"])
        except (KeyError, TypeError, ValueError):
            raise ModelFileError(f"{mpath}: feature_set/window/history missing or invalid") \
                from None
        if list(fs.columns) != list(manifest["feature_set"].get("columns", [])):
            raise ModelFileError(f"{mpath}: feature set {fs.number} columns differ from this "
                                 f"version of hapticpose")
        observation = load_observation(d / "observation")
        critic = NLLCritic.load(d / "critic")
        transition = load_transition(d / "transition")
        for name, comp in (("observation", observation), ("critic", critic)):
            if comp.feature_set.number != fs.number:
                raise ModelFileError(f"{d / name}: trained on feature set "
                                     f"{comp.feature_set.number}, manifest says {fs.number}")
            if comp.window != window:
                raise ModelFileError(f"{d / name}: window {comp.window}, manifest says {window}")
        if transition.history != history:
            raise ModelFileError(f"{d / 'transition'}: history {transition.history}, manifest "
                                 f"says {history}")
        entry = manifest.get("motion_prior", {})
        form = entry.get("form", "odometry")
        if form == "odometry":
            prior: MotionPrior = OdometryMotionPrior.load(d / "motion")
            if prior.feature_set.number != fs.number:
                raise ModelFileError(f"{d / 'motion'}: trained on feature set "
                                     f"{prior.feature_set.number}, manifest says {fs.number}")
        elif form == "gamma-difference":
            prior = GammaDifferenceMotion(observation)
            prior.base_var = np.asarray(entry["base_var"], np.float64)
            prior.calibration = np.asarray(entry["calibration"], np.float64)
        else:
            raise ModelFileError(f"{mpath}: unknown motion prior form {form!r}")
        extras: dict[str, dict[str, Any] | None] = {}
        for key, name in (("calibration", CALIBRATION_NAME), ("envelope", ENVELOPE_NAME)):
            path = d / name
            extras[key] = None
            if path.is_file():
                try:
                    value = json.loads(path.read_text())
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    raise ModelFileError(f"{path}: not valid JSON ({exc})") from None
                if not isinstance(value, dict):
                    raise ModelFileError(f"{path}: expected a JSON object")
                extras[key] = value
        return cls(fs, window, history, observation, critic, transition, prior, manifest,
                   **extras)

    def training_hashes(self) -> set[str]:
        """Content hashes of every episode used to fit or calibrate (train/critic/validation)."""
        roles = self.manifest.get("data", {}).get("roles", {})
        return {h for r in ("train", "critic", "validation") for h in roles.get(r, [])}


def _check_torch(t: torch.Tensor, shape: tuple[int | None, ...], name: str) -> None:
    if t.ndim != len(shape) or any(s is not None and s != a
                                   for s, a in zip(shape, t.shape, strict=True)):
        want = "(" + ", ".join("B" if s is None else str(s) for s in shape) + ")"
        raise ModelInputError(f"{name} must have shape {want}, got {tuple(t.shape)}")
