"""Causal windows of episodes and Γ's pose encoding (standardisation lives in `learned`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle

if TYPE_CHECKING:
    from hapticpose.estimation.base import ObservationModel


# Re-exported: these lived here before the move to `learned` and are still imported from here.
from hapticpose.estimation.learned.arrays import ModelInputError, check_array
from hapticpose.estimation.learned.standardize import Standardizer  # noqa: F401


def make_windows(features: np.ndarray, window: int) -> np.ndarray:
    """Causal sliding windows of one episode, padded at the start by repeating row 0.

    Args:
        features: (T, d) rows of one episode.
        window: w ≥ 1.

    Returns:
        (T, w, d): element ``[t]`` holds rows ``t-w+1 .. t`` (oldest first).
    """
    features = np.asarray(features)
    if features.ndim != 2:
        raise ModelInputError(f"features must have shape (T, d), got {features.shape}")
    n = features.shape[0]
    idx = np.arange(n)[:, None] + np.arange(-window + 1, 1)[None, :]
    return features[np.clip(idx, 0, None)]


def episode_windows(episodes: Sequence[Episode], window: int) -> np.ndarray:
    """Windows of every row of several episodes, concatenated: (N, w, 6)."""
    return np.concatenate([make_windows(ep.features, window) for ep in episodes], axis=0)


def episode_glances(episodes: Sequence[Episode]) -> np.ndarray:
    """The glance (true pose of row 0) repeated for every row: (N, 3)."""
    return np.concatenate([np.repeat(ep.pose[:1], len(ep), axis=0) for ep in episodes], axis=0)


def episode_starts(episodes: Sequence[Episode]) -> np.ndarray:
    """The first feature row of each row's episode: (N, 6) (the start-relative Γ's reference)."""
    return np.concatenate([np.repeat(ep.features[:1], len(ep), axis=0) for ep in episodes],
                          axis=0)


def start_kwargs(observation: ObservationModel, episodes: Sequence[Episode]
                 ) -> dict[str, np.ndarray]:
    """``{"start": episode_starts(episodes)}`` when Γ takes inputs relative to the episode start.

    For callers of ``predict_windows`` over whole episodes (critic residuals, evaluation); the
    starts are not built for a Γ that ignores them.
    """
    if observation.needs_start:
        return {"start": episode_starts(episodes)}
    return {}


def relative_to_start(windows: np.ndarray, start: np.ndarray, columns: Sequence[int],
                      base: np.ndarray) -> np.ndarray:
    """Replace ``columns`` of each window by ``x − x_start + base`` (numpy or torch).

    The actuator angles' baseline drifts between sessions (cyl30: the first-row q rises by ~0.06
    over the recording days for the same grasp); taking them relative to the episode's first row
    removes it. ``base`` (the training mean of the first rows) keeps the inputs in the range the
    input standardisation was fitted on.

    Args:
        windows: (N, w, 6) raw windows.
        start: (N, 6) first feature row of each window's episode.
        columns: feature columns (indices into the 6) to take relative.
        base: (len(columns),) added back after the subtraction.

    Returns:
        (N, w, 6), a new array / tensor.
    """
    cols = _columns_index(columns)
    if hasattr(windows, "clone"):  # torch
        import torch

        out = windows.clone()
        b = torch.as_tensor(np.asarray(base), dtype=windows.dtype)
        out[:, :, cols] = windows[:, :, cols] - start[:, None, cols].to(windows.dtype) + b
        return out
    out = np.array(windows, dtype=np.float64, copy=True)
    out[:, :, cols] = out[:, :, cols] - np.asarray(start)[:, None, cols] + np.asarray(base)
    return out


def pose_targets(pose: np.ndarray, glance: np.ndarray | None) -> np.ndarray:
    """What Γ learns: the (N, 3) pose, or with a glance the pose relative to it (θ wrapped).

    The glance is (N, 3) or (3,).
    """
    if glance is None:
        return pose
    rel = pose - glance
    rel[:, 2] = wrap_angle(rel[:, 2])
    return rel


def _columns_index(columns: Sequence[int]) -> list[int] | slice:
    """Columns as a slice if contiguous (indexing then gives a view, not a gather), else a list."""
    cols = [int(c) for c in columns]
    if cols and cols == list(range(cols[0], cols[-1] + 1)):
        return slice(cols[0], cols[-1] + 1)
    return cols


def episode_poses(episodes: Sequence[Episode]) -> np.ndarray:
    """True poses of every row: (N, 3) [x_mm, y_mm, θ_rad]."""
    return np.concatenate([ep.pose for ep in episodes], axis=0)


def circular_mean(theta_rad: np.ndarray) -> float:
    """Circular mean of angles (rad)."""
    return float(np.arctan2(np.mean(np.sin(theta_rad)), np.mean(np.cos(theta_rad))))


@dataclass
class PoseCoder:
    """Pose ↔ network target: standardised (x, y) and (cos, sin) of θ, so θ may cross ±π.

    Attributes:
        xy_mean: (2,) mm.
        xy_scale: (2,) mm, equal for x and y.
        theta_scale: rad; the θ loss weight is 1/theta_scale² so a standardised θ error counts
            as much as a standardised position error.
    """

    xy_mean: np.ndarray
    xy_scale: np.ndarray
    theta_scale: float

    @classmethod
    def fit(cls, pose: np.ndarray) -> PoseCoder:
        """Fit on (N, 3) training poses."""
        pose = check_array("pose", pose, (None, 3))
        mu = circular_mean(pose[:, 2])
        theta_scale = float(max(np.sqrt(np.mean(wrap_angle(pose[:, 2] - mu) ** 2)), 0.05))
        # One scale for x and y (the RMS of both): the loss is then proportional to the
        # Euclidean error in mm, the metric, instead of favouring the axis with less spread.
        xy_scale = float(max(np.sqrt(np.mean(pose[:, :2].var(axis=0))), 1e-3))
        return cls(pose[:, :2].mean(axis=0), np.full(2, xy_scale), theta_scale)

    def encode(self, pose: np.ndarray) -> np.ndarray:
        """(N, 3) pose → (N, 4) target [x̃, ỹ, cos θ, sin θ]."""
        xy = (pose[:, :2] - self.xy_mean) / self.xy_scale
        return np.column_stack([xy, np.cos(pose[:, 2]), np.sin(pose[:, 2])])

    def decode(self, out: np.ndarray) -> np.ndarray:
        """(N, 4) network output → (N, 3) pose [x_mm, y_mm, θ_rad]."""
        pose = np.empty((out.shape[0], 3))
        pose[:, :2] = out[:, :2] * self.xy_scale + self.xy_mean
        pose[:, 2] = np.arctan2(out[:, 3], out[:, 2])
        return pose

    def decode_torch(self, out, glance=None):  # noqa: ANN001, ANN201 - torch tensors
        """Torch form of `decode`: (..., 4) outputs [+ the glance] → (..., 3) float32 poses.

        The glance, (..., 3) or (3,), is what the outputs are relative to; θ wrapped to [−π, π).
        """
        import torch

        out = out.float()
        xy = out[..., :2] * torch.as_tensor(self.xy_scale, dtype=out.dtype) + \
            torch.as_tensor(self.xy_mean, dtype=out.dtype)
        th = torch.atan2(out[..., 3], out[..., 2])
        pose = torch.cat([xy, th[..., None]], dim=-1)
        if glance is not None:
            pose = pose + glance.to(pose.dtype)
            pose[..., 2] = torch.remainder(pose[..., 2] + np.pi, 2 * np.pi) - np.pi
        return pose

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for a weights file."""
        return {"xy_mean": self.xy_mean, "xy_scale": self.xy_scale,
                "theta_scale": np.array([self.theta_scale])}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str = "") -> PoseCoder:
        """Inverse of `to_arrays`."""
        return cls(np.asarray(arrays[prefix + "xy_mean"], np.float64),
                   np.asarray(arrays[prefix + "xy_scale"], np.float64),
                   float(np.asarray(arrays[prefix + "theta_scale"])[0]))
