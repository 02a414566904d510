"""The `Episode`: one grasp-to-drop recording, with validated arrays and units."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hapticpose.data.errors import DatasetError

#: Names of the six haptic feature columns, in order.
FEATURE_NAMES: tuple[str, ...] = ("q1", "q2", "L1", "L2", "F1", "F2")
#: Names of the pose columns, in order (mm, mm, rad).
POSE_NAMES: tuple[str, ...] = ("x_mm", "y_mm", "theta_rad")
#: Known ways an episode ends.
END_REASONS: tuple[str, ...] = ("drop", "load", "ok", "unknown")


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-π, π).

    Args:
        angle_rad: any shape, radians.

    Returns:
        Same shape, wrapped to [-π, π).
    """
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def _check_array(
    name: str, value: Any, shape: tuple[int | None, ...], *, source: str, allow_nan: bool = False
) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise DatasetError(f"{name} must be numeric, got dtype {arr.dtype}", path=source)
    arr = arr.astype(np.float64, copy=False)
    if arr.ndim != len(shape) or any(s is not None and s != a
                                     for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("T" if s is None else str(s) for s in shape) + ")"
        raise DatasetError(f"{name} must have shape {want}, got {arr.shape}", path=source)
    # One reduction on the common (valid) path; locate the bad row only when there is one.
    if not allow_nan and not np.isfinite(arr).all():
        row = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise DatasetError(f"{name} has a non-finite value", path=source, row=row)
    return arr


@dataclass(frozen=True, eq=False)
class Episode:
    """One episode of haptic features, actions and (optionally) the true object pose.

    Attributes:
        name: unique, human-readable name (e.g. ``cyl30/plan5/states_..._itr_0``).
        object: object name (``cyl30``, ``ellipse``, ...).
        time: (T,) seconds from the first row, strictly increasing.
        features: (T, 6) ``[q1, q2, L1, L2, F1, F2]``: normalised actuator positions, servo load
            units, FlX ADC counts (published data's units). A non-finite value is a *row*
            problem (a bad sensor read): the episode loads and the estimators gate that row.
        action: (T, 2) actuator set-point increments applied at step t (normalised units).
        pose: (T, 3) ``[x_mm, y_mm, theta_rad]`` true object pose, θ wrapped to [-π, π), or
            ``None`` when the pose was not tracked.
        end_reason: ``drop``, ``load``, ``ok`` or ``unknown``.
        settings: session constants (motor offsets, closing load); metadata, never features.
        source: the file it was read from (absolute path), or ``""``.
        content_hash: sha256 hex digest identifying the content (file bytes for published data).
        plan: the action plan folder (``plan5``) when known; used for plan-wise splits.
        setpoint: (T, 2) servo set-points, or ``None``.
    """

    name: str
    object: str
    time: np.ndarray
    features: np.ndarray
    action: np.ndarray
    pose: np.ndarray | None = None
    end_reason: str = "unknown"
    settings: dict[str, float] = field(default_factory=dict)
    source: str = ""
    content_hash: str = ""
    plan: str | None = None
    setpoint: np.ndarray | None = None

    def __post_init__(self) -> None:
        src = self.source or self.name
        time = _check_array("time", self.time, (None,), source=src)
        n = time.shape[0]
        if n < 1:
            raise DatasetError("episode has no rows", path=src)
        features = _check_array("features", self.features, (n, 6), source=src, allow_nan=True)
        action = _check_array("action", self.action, (n, 2), source=src)
        pose = None
        if self.pose is not None:
            pose = _check_array("pose", self.pose, (n, 3), source=src).copy()
            pose[:, 2] = wrap_angle(pose[:, 2])
        setpoint = None
        if self.setpoint is not None:
            setpoint = _check_array("setpoint", self.setpoint, (n, 2), source=src)
        steps = time[1:] - time[:-1]
        if n > 1 and steps.min() <= 0:
            row = int(np.argmax(steps <= 0)) + 1
            raise DatasetError("time is not strictly increasing", path=src, row=row)
        if self.end_reason not in END_REASONS:
            raise DatasetError(f"unknown end reason {self.end_reason!r}", path=src)
        for key, value in (("time", time), ("features", features), ("action", action),
                           ("pose", pose), ("setpoint", setpoint)):
            if value is not None:
                value.setflags(write=False)
            object.__setattr__(self, key, value)
        if not self.content_hash:
            object.__setattr__(self, "content_hash", self.array_hash())

    def __len__(self) -> int:
        return int(self.time.shape[0])

    @property
    def has_pose(self) -> bool:
        """Whether the true pose is known."""
        return self.pose is not None

    def array_hash(self) -> str:
        """sha256 of the arrays and identifying metadata (independent of the source file)."""
        digest = hashlib.sha256()
        for arr in (self.time, self.features, self.action, self.pose, self.setpoint):
            digest.update(b"-" if arr is None else np.ascontiguousarray(arr, "<f8").tobytes())
        digest.update(json.dumps([self.object, self.end_reason], sort_keys=True).encode())
        return digest.hexdigest()

    def slice(self, start: int, stop: int) -> Episode:
        """Rows ``start:stop`` as a new episode (time re-based to 0)."""
        sl = slice(start, stop)
        return Episode(
            name=f"{self.name}[{start}:{stop}]",
            object=self.object,
            time=self.time[sl] - self.time[sl][0],
            features=self.features[sl],
            action=self.action[sl],
            pose=None if self.pose is None else self.pose[sl],
            end_reason=self.end_reason if stop >= len(self) else "unknown",
            settings=dict(self.settings),
            source=self.source,
            plan=self.plan,
            setpoint=None if self.setpoint is None else self.setpoint[sl],
        )
