"""Pose motion prior: the pose change s_{t+1} − s_t over one step, with its covariance Q_t.

Two forms, both measured by `motion_errors` (benchmarks/models.py prints them):

* `OdometryMotionPrior` — "haptic odometry": a one-member `DeltaEnsemble` maps the feature rows
  t−k..t+1 and the action a_t straight to Δs (world frame, θ difference wrapped) with a per-axis
  log-variance head.
* `GammaDifferenceMotion` — the observation model differenced: Γ(window at t+1) − Γ(window at t),
  with a constant per-axis variance fitted on validation episodes.

Measured on cyl30 (set 7) the odometry form is far better over 1–100 steps (see the manifest's
``motion`` entry and the report), so it is what `train` keeps by default.

Q is calibrated on validation episodes over a horizon of several steps (default 10), because the
odometry error is correlated from step to step: a one-step calibration would make the integrated
uncertainty of a chain of motion factors overconfident.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.data.features import FeatureSet
from hapticpose.estimation.learned import fitting
from hapticpose.estimation.learned.arrays import ModelInputError, check_array
from hapticpose.estimation.learned.batched import init_members
from hapticpose.estimation.learned.components import (
    SavedComponent,
    module_arrays,
    module_state,
    set_float_arrays,
)
from hapticpose.estimation.learned.fitting import FitConfig, to_tensor
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.observation.base import WindowObservationModel
from hapticpose.estimation.observation.windows import make_windows
from hapticpose.estimation.transition.mlp import DROP_TRIM_ROWS
from hapticpose.estimation.transition.nets import (
    STATS,
    DeltaEnsemble,
    fit_stats,
    mean_var_loss,
)

#: Variance floor per axis (mm², mm², rad²) so Q is never singular.
VAR_FLOOR = np.array([1e-4, 1e-4, 1e-8])


def trimmed(ep: Episode) -> int:
    """Rows of ``ep`` usable for dynamics (the falling rows of a drop removed)."""
    return max(len(ep) - (DROP_TRIM_ROWS if ep.end_reason == "drop" else 0), 1)


def pose_deltas(pose: np.ndarray) -> np.ndarray:
    """(T, 3) poses → (T−1, 3) steps s_{t+1} − s_t, θ wrapped."""
    d = np.diff(pose, axis=0)
    d[:, 2] = wrap_angle(d[:, 2])
    return d


def _odometry_loss(net: torch.nn.Module, batch: tuple) -> torch.Tensor:
    """Gaussian NLL of the standardised pose step (rows, action, delta)."""
    r, a, d = batch
    return mean_var_loss(net(r, a), d)


class MotionPrior(abc.ABC):
    """Δs_t from the feature rows up to t+1 and the action a_t.

    Attributes:
        rows: how many raw feature rows (oldest first, ending at t+1) one prediction needs.
        calibration: (3,) per-axis factors on σ (fitted by `calibrate`).
    """

    form: str = ""
    rows: int = 2

    def __init__(self) -> None:
        self.calibration = np.ones(3)
        self.info: dict = {}

    @abc.abstractmethod
    def _raw(self, rows: np.ndarray, action: np.ndarray, glance: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Uncalibrated (delta (N, 3), var (N, 3)) of (N, rows, 6) rows and (N, 2) actions."""

    def delta_rows(self, rows: np.ndarray, action: np.ndarray, glance: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated (delta (N, 3) [dx_mm, dy_mm, dθ_rad], var (N, 3)) of a batch."""
        rows = check_array("rows", rows, (None, self.rows, 6))
        action = check_array("action", action, (rows.shape[0], 2))
        return self._calibrated(rows, action, glance)

    def _calibrated(self, rows: np.ndarray, action: np.ndarray, glance: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """`delta_rows` on checked inputs (the online filter checks its rows once)."""
        delta, var = self._raw(rows, action, glance)
        return delta, np.maximum(var * self.calibration ** 2, VAR_FLOOR)

    def episode_rows(self, features: np.ndarray) -> np.ndarray:
        """(T, 6) → (T−1, rows, 6): the rows ending at t+1 for every step t."""
        return make_windows(features, self.rows)[1:]

    def motion(self, features: np.ndarray, action: np.ndarray,
               glance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One episode: (T, 6), (T, 2) [, (3,)] → (delta (T−1, 3), var (T−1, 3))."""
        features = check_array("features", features, (None, 6))
        action = check_array("action", action, (features.shape[0], 2))
        g = None if glance is None else np.repeat(np.asarray(glance, float)[None],
                                                  max(features.shape[0] - 1, 0), axis=0)
        if features.shape[0] < 2:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return self.delta_rows(self.episode_rows(features), action[:-1], g)

    def calibrate(self, episodes: Sequence[Episode], horizon: int = 10) -> np.ndarray:
        """Per-axis σ factor so the error of ``horizon``-step sums has unit normalised square."""
        self.calibration = np.ones(3)
        errs, variances = [], []
        for ep in episodes:
            n = trimmed(ep)
            if n <= horizon:
                continue
            cd, ct, cv = running_sums(self, ep, n)
            errs.append((cd[horizon:] - cd[:-horizon]) - (ct[horizon:] - ct[:-horizon]))
            variances.append(cv[horizon:] - cv[:-horizon])
        if not errs:
            raise ModelInputError(f"no validation episode longer than {horizon} rows")
        e, v = np.concatenate(errs), np.concatenate(variances)
        self.calibration = np.sqrt(np.mean(e ** 2 / v, axis=0))
        self.info["calibration_horizon"] = horizon
        return self.calibration

    def _needs_glance(self) -> bool:
        return False


class OdometryMotionPrior(SavedComponent, MotionPrior):
    """Haptic odometry: a one-member `DeltaEnsemble` over rows t−k..t+1 + a_t → Δs.

    The rows hold the feature set's columns.
    """

    form = "odometry"
    role = "motion"
    backend = "odometry"

    def __init__(self, feature_set: FeatureSet, history: int = 2,
                 hidden: tuple[int, ...] = (128, 128), fit: FitConfig | None = None):
        super().__init__()
        self.feature_set = feature_set
        self.history = int(history)
        self.rows = self.history + 2
        self.hidden = tuple(hidden)
        self.fit_config = fit or FitConfig(epochs=30, batch_size=512, lr=2e-3,
                                           weight_decay=1e-5, patience=5)
        self.delta_scale = np.ones(3)
        self.net: DeltaEnsemble | None = None

    def _samples(self, episodes: Sequence[Episode]) -> tuple[np.ndarray, ...]:
        rows, acts, deltas = [], [], []
        for ep in episodes:
            n = trimmed(ep)
            if n < 2:
                continue
            rows.append(self.episode_rows(ep.features[:n]))
            acts.append(ep.action[:n - 1])
            deltas.append(pose_deltas(ep.pose[:n]))
        if not rows:
            raise ModelInputError("no pose steps to train the motion prior on")
        return np.concatenate(rows), np.concatenate(acts), np.concatenate(deltas)

    def fit(self, episodes: Sequence[Episode], *, seed: int = 0,
            validation: Sequence[Episode] | None = None, progress: bool = False
            ) -> OdometryMotionPrior:
        """Train on the pose steps of ``episodes``; ``validation`` stops early."""
        rows, act, delta = self._samples(episodes)
        self.delta_scale = Standardizer.fit(delta, floor=1e-4).scale
        stats = fit_stats(rows, act, self.feature_set.columns)
        self.net = DeltaEnsemble(1, self.rows, self.feature_set.columns, stats, self.hidden, 6)
        init_members(self.net, [seed])
        train = (to_tensor(rows), to_tensor(act), to_tensor(delta / self.delta_scale))
        val = None
        if validation:
            vr, va, vd = self._samples(validation)
            val = (to_tensor(vr), to_tensor(va), to_tensor(vd / self.delta_scale))

        hist = fitting.fit_network(self.net, _odometry_loss, train, val, self.fit_config, seed,
                           label="motion prior", progress=progress)
        self.info = {"epochs": hist["epochs"], "best_epoch": hist["best_epoch"],
                     "train_rows": int(rows.shape[0])}
        return self

    def adapt(self, episodes: Sequence[Episode], validation: Sequence[Episode], *,
              strengths: Sequence[float], fit: FitConfig, seed: int,
              folds: Sequence[tuple[Sequence[Episode], Sequence[Episode]]] = ()) -> dict:
        """Fine-tune on the pose steps of ``episodes``, pulled toward the current weights.

        The pull strength is chosen on ``validation``; re-run `calibrate` afterwards. Returns
        the `fine_tune_network` record.
        ``folds`` (``(fitted, validation)`` episode pairs): choose the pull strength and the
        epoch count by cross-validation over them instead (`fine_tune_network_folds`, through
        `fine_tune_episodes`).
        """
        fitting.seed_torch(seed)
        return fitting.fine_tune_episodes(self.net, _odometry_loss, self._tensors, episodes,
                                          validation, folds, fit, seed, strengths)[0]

    def _tensors(self, episodes: Sequence[Episode]) -> tuple[torch.Tensor, ...]:
        """(rows, action, scaled pose step) training tensors of ``episodes``."""
        rows, act, delta = self._samples(episodes)
        return to_tensor(rows), to_tensor(act), to_tensor(delta / self.delta_scale)

    def _raw(self, rows: np.ndarray, action: np.ndarray, glance: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray]:
        from hapticpose.estimation.inference import to_inference

        fast = to_inference(self.net)
        if 0 < rows.shape[0] <= 16384:                                   # one chunk
            out = fast.numpy(rows, action)[0]
        else:
            outs = [fast(to_tensor(rows[i:i + 16384]), to_tensor(action[i:i + 16384]))[0]
                    .double().numpy() for i in range(0, rows.shape[0], 16384)]
            out = np.concatenate(outs) if outs else np.zeros((0, 6))
        return out[:, :3] * self.delta_scale, np.exp(out[:, 3:]) * self.delta_scale ** 2

    def _component(self) -> tuple[FeatureSet, int, dict, dict[str, np.ndarray]]:
        arrays = module_arrays(self.net) | {"delta_scale": self.delta_scale,
                                            "calibration": self.calibration}
        config = {"form": self.form, "history": self.history, "hidden": list(self.hidden),
                  "fit": dataclasses.asdict(self.fit_config), "info": self.info}
        return self.feature_set, self.rows, config, arrays

    @classmethod
    def _from_arrays(cls, fs: FeatureSet, manifest: dict, arrays: dict[str, np.ndarray]
                     ) -> OdometryMotionPrior:
        cfg = manifest["config"]
        prior = cls(fs, int(cfg["history"]), tuple(cfg["hidden"]), FitConfig(**cfg["fit"]))
        set_float_arrays(prior, arrays, ("delta_scale", "calibration"))
        state = module_state(arrays)
        stats = {k: state[f"input.{k}"].numpy() for k in STATS}
        prior.net = DeltaEnsemble(1, prior.rows, fs.columns, stats, prior.hidden, 6)
        prior.net.load_state_dict(state)
        prior.net.eval()
        return prior

    def torch_delta(self, rows: torch.Tensor, action: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Torch form: (B, rows, 6), (B, 2) → (delta (B, 3), var (B, 3)), no grad."""
        from hapticpose.estimation.inference import to_inference

        with torch.no_grad():
            out = to_inference(self.net)(rows.float(), action.float())[0]
            scale = torch.as_tensor(self.delta_scale, dtype=torch.float32)
            var = torch.exp(out[:, 3:]) * (scale * torch.as_tensor(
                self.calibration, dtype=torch.float32)) ** 2
            var = torch.maximum(var, torch.as_tensor(VAR_FLOOR, dtype=torch.float32))
        return (out[:, :3] * scale).to(rows.dtype), var.to(rows.dtype)


class GammaDifferenceMotion(MotionPrior):
    """Γ(window at t+1) − Γ(window at t), constant per-axis variance (fit on validation)."""

    form = "gamma-difference"

    def __init__(self, observation: WindowObservationModel):
        super().__init__()
        self.observation = observation
        self.rows = observation.window + 1
        self.base_var = np.ones(3)

    def _needs_glance(self) -> bool:
        return self.observation.feature_set.glance

    def fit_variance(self, episodes: Sequence[Episode]) -> np.ndarray:
        """Per-axis one-step error variance on ``episodes``."""
        self.base_var = np.ones(3)
        self.calibration = np.ones(3)
        errs = []
        for ep in episodes:
            n = trimmed(ep)
            g = ep.pose[0] if self._needs_glance() else None
            d, _ = self.motion(ep.features[:n], ep.action[:n], g)
            errs.append(d - pose_deltas(ep.pose[:n]))
        self.base_var = np.maximum(np.mean(np.concatenate(errs) ** 2, axis=0), VAR_FLOOR)
        return self.base_var

    def _raw(self, rows: np.ndarray, action: np.ndarray, glance: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray]:
        after = self.observation.predict_windows(rows[:, 1:], glance)
        before = self.observation.predict_windows(rows[:, :-1], glance)
        d = after - before
        d[:, 2] = wrap_angle(d[:, 2])
        return d, np.repeat(self.base_var[None], rows.shape[0], axis=0)


def running_sums(prior: MotionPrior, ep: Episode, n: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The prior's summed steps, the true ones and the summed variances over the first ``n`` rows.

    Returns:
        Three (n, 3) arrays from 0 at row 0: Σ delta, Σ true delta, Σ var, so that a span
        t0..t0+h is ``a[t0 + h] − a[t0]``.
    """
    g = ep.pose[0] if prior._needs_glance() else None
    delta, var = prior.motion(ep.features[:n], ep.action[:n], g)
    zero = np.zeros(3)
    return tuple(np.vstack([zero, np.cumsum(a, 0)])
                 for a in (delta, pose_deltas(ep.pose[:n]), var))


def span_errors(prior: MotionPrior, episodes: Sequence[Episode], horizons: Sequence[int]
                ) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The prior's h-step sums against the truth over every start row (drop rows trimmed).

    Returns:
        ``{h: (error (n, 3), true displacement (n, 3), summed variance (n, 3))}`` for every
        horizon h some episode is longer than; error = Σ delta − (s_{t0+h} − s_{t0}).
    """
    acc: dict[int, list] = {h: [] for h in horizons}
    for ep in episodes:
        n = trimmed(ep)
        cd, ct, cv = running_sums(prior, ep, n)
        for h in horizons:
            if n <= h:
                continue
            tru = ct[h:] - ct[:-h]
            acc[h].append(((cd[h:] - cd[:-h]) - tru, tru, cv[h:] - cv[:-h]))
    return {h: tuple(np.concatenate([p[i] for p in parts]) for i in range(3))
            for h, parts in acc.items() if parts}


def motion_errors(prior: MotionPrior, episodes: Sequence[Episode],
                  horizons: Sequence[int] = (1, 10, 50, 100)) -> dict[str, dict[str, float]]:
    """Integrated motion error from a known start, against the zero-motion baseline.

    For every start row t0 and horizon h, the prior's summed steps t0..t0+h are compared with the
    true displacement s_{t0+h} − s_{t0} (drop rows trimmed).

    Returns:
        ``{str(h): {"position_rmse_mm", "zero_position_rmse_mm", "orientation_rmse_deg",
        "zero_orientation_rmse_deg", "nees", "samples"}}``.
    """
    out = {}
    for h, (e, t, v) in span_errors(prior, episodes, horizons).items():
        out[str(h)] = {
            "position_rmse_mm": float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, 1)))),
            "zero_position_rmse_mm": float(np.sqrt(np.mean(np.sum(t[:, :2] ** 2, 1)))),
            "orientation_rmse_deg": float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2)))),
            "zero_orientation_rmse_deg": float(np.degrees(np.sqrt(np.mean(t[:, 2] ** 2)))),
            "nees": float(np.mean(np.sum(e ** 2 / v, 1))),
            "samples": int(e.shape[0]),
        }
    return out


def load_motion(directory: Path) -> OdometryMotionPrior:
    """Load a saved motion prior (the odometry form is the one that is saved)."""
    return OdometryMotionPrior.load(directory)
