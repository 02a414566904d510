"""`ModelSet`: the trained bundle (Γ, critic, transition, motion prior) that estimators consume.

Saved as a directory, format version 3 (`ModelSet.save`; the full format is in
``docs/model-set.md``)::

    DIR/manifest.json                 format, version, feature set, window, history, components,
                                      motion prior, provenance, the sha256 of every other file
                                      and its own, training data hashes per role, metrics
    DIR/calibration.json              the estimators' fusion parameters (optional)
    DIR/envelope.json                 the training envelope of every feature (optional)
    DIR/observation/component.json    + weights.safetensors   (Γ)
    DIR/critic/component.json         + weights.safetensors   (C → R_t)
    DIR/transition/component.json     + weights.safetensors   (feature-space f)
    DIR/motion/component.json         + weights.safetensors   (pose motion prior, odometry form)
    DIR/stream_observation/component.json + weights.safetensors (stateful Γ, optional)

Nothing is pickled; every file's sha256 is checked on load; older formats are read through
`hapticpose.estimation.upgrade` only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from hapticpose.data.features import FeatureSet, feature_set
from hapticpose.data.store import atomic_write_json
from hapticpose.estimation.base import TransitionModel
from hapticpose.estimation.critic.nll import NLLCritic, diag_cov
from hapticpose.estimation.envelope import Envelope, EnvelopeError
from hapticpose.estimation.learned.arrays import ModelInputError, check_array
from hapticpose.estimation.learned.components import ModelFileError, feature_set_entry
from hapticpose.estimation.learned.schema import FORMAT_VERSION, MODELSET_FORMAT
from hapticpose.estimation.learned.setfiles import (
    CALIBRATION_NAME,
    ENVELOPE_NAME,
    MANIFEST_NAME,
)
from hapticpose.estimation.motion import (
    GammaDifferenceMotion,
    MotionPrior,
    OdometryMotionPrior,
)
from hapticpose.estimation.observation.base import WindowObservationModel
from hapticpose.estimation.observation.stream import STREAM_DIR, StreamObservationModel
from hapticpose.estimation.start_prior import StartPrior, StartPriorError, start_prior_of

MODELSET_VERSION = FORMAT_VERSION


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
        stream_observation: the stateful Γ (`StreamObservationModel`) the controllers use with
            ``--gamma stream`` / ``auto``, or None (`hapticpose train` fits it unless
            ``--no-stream-gamma``).
        source_version: the format version the set had on disk (1: read through the
            version-1 converter, read-only).
        sha256: the hash naming the set as saved (``manifest["sha256"]``; a derived set puts
            its parent's in ``manifest["base"] = {"sha256": ..., "path": ...}``).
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
        self.stream_observation: StreamObservationModel | None = None
        #: The format version the set had on disk (1: loaded read-only through the converters).
        self.source_version = MODELSET_VERSION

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
    @property
    def start_prior(self) -> StartPrior | None:
        """The start prior the calibration fitted (`hapticpose.estimation.start_prior`), or None.

        None for an older calibration, a set with the glance, or too few labelled episodes.
        """
        return start_prior_of(self)

    @property
    def theta_floor(self) -> bool:
        """Whether the measurements' θ variance is at least Γ's own θ spread.

        The spread is `WindowObservationModel.predict_with_theta_spread`'s. The calibration
        decides (``calibration["measurement"]["theta_floor"]``); False without one.
        """
        return bool(((self.calibration or {}).get("measurement") or {}).get("theta_floor"))

    def _floor_theta(self, theta_floor: bool) -> bool:
        if theta_floor and not self.observation.has_theta_spread:
            raise ModelInputError(f"the {self.observation.backend} observation model gives no "
                                  f"θ spread to floor the θ variance with")
        return bool(theta_floor)

    def measure(self, features: np.ndarray, glance: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Causal measurements of one episode.

        θ's variance is floored where the set's calibration says so (`theta_floor`).

        Args:
            features: (T, 6) raw features.
            glance: (3,) true pose of row 0 (required for glance sets, ignored otherwise).

        Returns:
            ``(z (T, 3) [x_mm, y_mm, θ_rad], R (T, 3, 3) [mm², mm², rad²])``; row t uses rows ≤ t.
        """
        return self.measure_with(features, glance, theta_floor=self.theta_floor)

    def measure_with(self, features: np.ndarray, glance: np.ndarray | None = None, *,
                     theta_floor: bool) -> tuple[np.ndarray, np.ndarray]:
        """`measure` with the θ floor chosen here.

        R's θ variance raised to Γ's own θ spread
        (`WindowObservationModel.predict_with_theta_spread`) where that is larger, or not.

        Raises:
            ModelInputError: ``theta_floor`` for a Γ without that spread (the local GP).
        """
        from hapticpose.estimation.observation.windows import make_windows

        features = check_array("features", features, (None, 6))
        windows = make_windows(features, self.window)
        g = self._glance(glance, features.shape[0])
        start = self._start(features[0], features.shape[0])
        R = diag_cov(self.critic.sigma_windows(windows, g))
        if not self._floor_theta(theta_floor):
            return self.observation.predict_windows(windows, g, **start), R
        windows, g = self.observation.check_inputs(windows, g)
        z, theta_var = self.observation.predict_with_theta_spread(windows, g, **start)
        R[:, 2, 2] = np.maximum(R[:, 2, 2], theta_var)
        return z, R

    @property
    def has_member_spread(self) -> bool:
        """Whether Γ is an ensemble that can say how far its members disagree."""
        return bool(getattr(self.observation, "has_member_spread", False))

    def member_spread(self, features: np.ndarray, glance: np.ndarray | None = None
                      ) -> np.ndarray:
        """(T,) σ_x + σ_y of Γ's members' positions per row of one episode [mm].

        Row t uses rows ≤ t, as `measure`.

        Raises:
            ModelInputError: Γ is not an ensemble (`has_member_spread`).
        """
        from hapticpose.estimation.observation.windows import make_windows

        features = check_array("features", features, (None, 6))
        self._check_member_spread()
        windows, g = self.observation.check_inputs(
            make_windows(features, self.window), self._glance(glance, features.shape[0]))
        return self.observation.member_position_spread(
            windows, g, **self._start(features[0], features.shape[0]))

    def measure_window_with_spread(self, window: np.ndarray, glance: np.ndarray | None = None,
                                   start: np.ndarray | None = None
                                   ) -> tuple[np.ndarray, np.ndarray, float]:
        """`measure_window` and the window's `member_spread` [mm] from one pass of Γ's members.

        For a filter step whose residual scale reads the spread: ``(z (3,), R (3, 3), spread)``.
        """
        self._check_member_spread()
        windows = check_array("window", window, (self.window, 6))[None]
        g = self._glance(glance, 1)
        R = diag_cov(self.critic._sigma(windows, g))[0]
        z, theta_var, spread = self.observation.predict_with_member_spread(
            windows, g, **self._start(start, 1))
        if self._floor_theta(self.theta_floor):
            R[2, 2] = max(R[2, 2], float(theta_var[0]))
        return z[0], R, float(spread[0])

    def _check_member_spread(self) -> None:
        if not self.has_member_spread:
            raise ModelInputError(f"the {self.observation.backend} observation model of this set "
                                  f"has one member: it cannot say how far members disagree")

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

        θ's variance floored as in `measure`.

        ``start``: the episode's first (6,) feature row, required when Γ takes inputs relative
        to it (``observation.needs_start``).
        """
        windows = check_array("window", window, (self.window, 6))[None]
        g = self._glance(glance, 1)
        # checked once here, not again by Γ and the critic (this runs every filter step)
        R = diag_cov(self.critic._sigma(windows, g))[0]
        if not self._floor_theta(self.theta_floor):
            return self.observation.predict_checked(windows, g, **self._start(start, 1))[0], R
        z, theta_var = self.observation.predict_with_theta_spread(windows, g,
                                                                  **self._start(start, 1))
        R[2, 2] = max(R[2, 2], float(theta_var[0]))
        return z[0], R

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
    @property
    def sha256(self) -> str | None:
        """The hash naming this set as saved or loaded (None before the first save)."""
        return self.manifest.get("sha256")

    def save(self, directory: str | Path) -> None:
        """Write the model set to ``directory`` atomically (format version 3, `docs/model-set.md`).

        The set is written into a temporary sibling folder and swapped into place at the end:
        an existing set at ``directory`` stays whole and loadable until then, and is replaced
        entirely (never a mix of old and new components).

        Raises:
            ModelFileError: ``directory`` is a file or a non-empty folder that is not a model
                set (it is never replaced), or the manifest fails the schema.
        """
        from hapticpose.estimation.learned import setfiles

        def fill(tmp: Path) -> dict[str, Any]:
            self.observation.save(tmp / "observation")
            self.critic.save(tmp / "critic")
            self.transition.save(tmp / "transition")
            if self.stream_observation is not None:
                self.stream_observation.save(tmp / STREAM_DIR)
            motion_entry: dict[str, Any] = {
                "form": self.motion_prior.form,
                "calibration": [float(c) for c in self.motion_prior.calibration],
                "base_var": None}
            if isinstance(self.motion_prior, OdometryMotionPrior):
                self.motion_prior.save(tmp / "motion")
            else:
                motion_entry["base_var"] = [float(v) for v in self.motion_prior.base_var]
            for name, value in ((CALIBRATION_NAME, self.calibration),
                                (ENVELOPE_NAME, self.envelope)):
                if value is not None:
                    atomic_write_json(tmp / name, _checked_extra(value, tmp / name))
            odometry = isinstance(self.motion_prior, OdometryMotionPrior)
            return {
                "format": MODELSET_FORMAT, "version": MODELSET_VERSION,
                "feature_set": feature_set_entry(self.feature_set),
                "window": self.window, "history": self.history,
                "components": {
                    "observation": {"dir": "observation", "backend": self.observation.backend},
                    "critic": {"dir": "critic", "backend": self.critic.backend},
                    "transition": {"dir": "transition", "backend": self.transition.backend},
                    "motion": {"dir": "motion", "backend": "odometry"} if odometry else None,
                    "stream_observation": None if self.stream_observation is None else {
                        "dir": STREAM_DIR, "backend": self.stream_observation.backend}},
                "motion_prior": motion_entry,
                "calibration": CALIBRATION_NAME if self.calibration is not None else None,
                "envelope": ENVELOPE_NAME if self.envelope is not None else None,
                "provenance": setfiles.provenance(),
                "upgraded": list(self.manifest.get("upgraded", [])),
                "base": self.manifest.get("base"),
                "data": dict(self.manifest.get("data", {})),
                "training": dict(self.manifest.get("training", {})),
            }

        self.manifest = setfiles.write_set(Path(directory), fill)

    @classmethod
    def load(cls, directory: str | Path) -> ModelSet:
        """Load a model set written by `save`, checked (`docs/model-set.md`).

        Version 2 is verified file by file (hashes over every file, the manifest's own hash,
        the schema of every JSON file, finite weights, positive scales, consistent shapes and
        feature sets). A version-1 set (written before this format) is read-only: converted in
        memory by the same converters as ``hapticpose models upgrade`` and value-checked the
        same way, but its JSON files carry no hashes; upgrade it to seal it.

        Raises:
            ModelFileError: the first problem found, in one line naming the file.
        """
        from hapticpose.estimation.upgrade import read_document

        d = Path(directory)
        return cls.from_document(read_document(d), d)

    @classmethod
    def from_document(cls, doc: Any, directory: Path) -> ModelSet:
        """Build and check the set held by a `SetDocument` read from ``directory``."""
        from hapticpose.estimation.learned import schema
        from hapticpose.estimation.learned.components import parse_component
        from hapticpose.estimation.observation.base import observation_from_component
        from hapticpose.estimation.transition import transition_from_component

        d = Path(directory)
        mpath = d / MANIFEST_NAME
        try:
            man = schema.validate(schema.ModelSetManifest, doc.manifest, str(mpath))
        except ValueError as exc:
            raise ModelFileError(str(exc)) from None
        try:
            fs = feature_set(man.feature_set.number)
        except KeyError:
            raise ModelFileError(f"{mpath}: unknown feature set {man.feature_set.number}") \
                from None
        if list(fs.columns) != man.feature_set.columns or fs.glance != man.feature_set.glance:
            raise ModelFileError(f"{mpath}: feature set {fs.number} columns differ from this "
                                 f"version of hapticpose")

        def part(ref: Any, role: str) -> tuple[dict, dict[str, np.ndarray], Path]:
            if ref.dir not in doc.components:
                raise ModelFileError(f"{d / ref.dir}: missing component")
            data, blob = doc.components[ref.dir]
            cm, arrays = parse_component(data, blob, d / ref.dir, role, backend=ref.backend)
            return cm, arrays, d / ref.dir

        c = man.components
        observation = observation_from_component(*part(c.observation, "observation"))
        critic = NLLCritic.from_component(*part(c.critic, "critic"))
        tm, tarrays, tdir = part(c.transition, "transition")
        transition = transition_from_component(tm, tarrays, tdir)
        for name, comp in (("observation", observation), ("critic", critic)):
            if comp.feature_set.number != fs.number:
                raise ModelFileError(f"{d / name}: trained on feature set "
                                     f"{comp.feature_set.number}, manifest says {fs.number}")
            if comp.window != man.window:
                raise ModelFileError(f"{d / name}: window {comp.window}, manifest says "
                                     f"{man.window}")
        if transition.history != man.history or tm["window"] != man.history + 1:
            raise ModelFileError(f"{tdir}: history {transition.history}, manifest says "
                                 f"{man.history}")
        entry = man.motion_prior
        if entry.form == "odometry":
            mm, marrays, mdir = part(c.motion, "motion")
            prior: MotionPrior = OdometryMotionPrior.from_component(mm, marrays, mdir)
            if prior.feature_set.number != fs.number:
                raise ModelFileError(f"{mdir}: trained on feature set "
                                     f"{prior.feature_set.number}, manifest says {fs.number}")
            if mm["window"] != prior.rows or prior.rows > man.window + 1:
                raise ModelFileError(f"{mdir}: {mm['window']} rows per step, history "
                                     f"{prior.history}: inconsistent with the set's window")
            if not np.array_equal(prior.calibration, np.asarray(entry.calibration)):
                raise ModelFileError(f"{mdir}: calibration differs from the manifest's "
                                     f"motion_prior entry")
        else:
            if getattr(observation, "needs_start", False):
                raise ModelFileError(f"{mpath}: a gamma-difference motion prior needs a Γ "
                                     f"without start-relative inputs")
            prior = GammaDifferenceMotion(observation)
            prior.base_var = np.asarray(entry.base_var, np.float64)
            prior.calibration = np.asarray(entry.calibration, np.float64)
        extras: dict[str, dict[str, Any] | None] = {}
        for key, name in (("calibration", CALIBRATION_NAME), ("envelope", ENVELOPE_NAME)):
            value = doc.extras.get(key)
            extras[key] = None if value is None else _checked_extra(value, d / name)
        try:
            models = cls(fs, man.window, man.history, observation, critic, transition, prior,
                         doc.manifest, **extras)
        except ValueError as exc:
            raise ModelFileError(f"{mpath}: components do not fit together ({exc})") from None
        models.source_version = doc.source_version
        if c.stream_observation is not None:
            sm, sarrays, sdir = part(c.stream_observation, "observation")
            stream = StreamObservationModel.from_component(sm, sarrays, sdir)
            if stream.feature_set.number != fs.number:
                raise ModelFileError(f"{sdir}: trained on feature set "
                                     f"{stream.feature_set.number}, manifest says {fs.number}")
            models.stream_observation = stream
        models._probe(d)
        return models

    def _probe(self, directory: Path) -> None:
        """One forward pass of every component on a zero sample: shapes fit, outputs finite."""
        w = np.zeros((self.window, 6))
        glance = np.zeros(3) if self.feature_set.glance else None
        try:
            z, r = self.measure_window(w, glance, np.zeros(6))
            d, q = self.motion_step(w, np.zeros(6), np.zeros(2), glance)
            hist = np.zeros((1, self.history + 1, 6))
            mean, var = self.transition.predict_delta(hist, np.zeros((1, 2)))
        except (RuntimeError, ValueError, IndexError) as exc:
            raise ModelFileError(f"{directory}: the components' weights do not fit together "
                                 f"({str(exc).splitlines()[0]})") from None
        for name, out in (("observation", z), ("critic", r), ("motion", q), ("motion", d),
                          ("transition", mean), ("transition", var)):
            if not np.isfinite(out).all():
                raise ModelFileError(f"{directory / name}: a non-finite output on a zero sample")

    def training_hashes(self) -> set[str]:
        """Content hashes of every episode used to fit or calibrate.

        Train/critic/validation, and the episodes an adapted set was fine-tuned and calibrated
        on.
        """
        roles = self.manifest.get("data", {}).get("roles", {})
        return {h for r in ("train", "critic", "validation", "adapt", "adapt_calibration")
                for h in roles.get(r, [])}


def _checked_extra(value: Any, path: Path) -> dict[str, Any]:
    """``calibration.json`` (finite numbers) / ``envelope.json`` (no NaN) content, checked."""
    from hapticpose.estimation.learned.schema import non_finite_path

    if not isinstance(value, dict):
        raise ModelFileError(f"{path}: expected a JSON object")
    bad = non_finite_path(value, allow_inf=path.name == ENVELOPE_NAME)
    if bad is not None:
        raise ModelFileError(f"{path}: key {bad!r} is not a finite number")
    if path.name == CALIBRATION_NAME and value.get("start_prior") is not None:
        try:
            StartPrior.from_dict(value["start_prior"])
        except StartPriorError as exc:
            raise ModelFileError(f"{path}: {exc}") from None
    if path.name == ENVELOPE_NAME:
        # Parsed here, not first at an episode's run, so that a malformed file is blamed on
        # itself rather than on the episode being estimated.
        try:
            Envelope.from_dict(value)
        except EnvelopeError as exc:
            raise ModelFileError(f"{path}: {str(exc).removeprefix('envelope: ')}") from None
    return value


def _check_torch(t: torch.Tensor, shape: tuple[int | None, ...], name: str) -> None:
    if t.ndim != len(shape) or any(s is not None and s != a
                                   for s, a in zip(shape, t.shape, strict=True)):
        want = "(" + ", ".join("B" if s is None else str(s) for s in shape) + ")"
        raise ModelInputError(f"{name} must have shape {want}, got {tuple(t.shape)}")
