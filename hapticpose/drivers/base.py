"""The `Hand` interface: what every hand backend (simulation, hardware, replay) provides."""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HapticSample:
    """One synchronised reading of the hand, in the published data's units.

    Attributes:
        time: seconds since the hand's episode started.
        q: (2,) actuator positions, normalised servo units (as column 3–4 of the published data).
        load: (2,) actuator loads, servo load units (columns 5–6; the fingers' signs are opposite).
        force: (2,) FlX-finger readings, ADC counts relative to the episode start (columns 7–8).
    """

    time: float
    q: np.ndarray
    load: np.ndarray
    force: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q", "load", "force"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (2,):
                raise ValueError(f"HapticSample.{name} must have shape (2,), got {arr.shape}")
            object.__setattr__(self, name, arr)

    @property
    def features(self) -> np.ndarray:
        """(6,) ``[q1, q2, L1, L2, F1, F2]``, the layout of `Episode.features`."""
        return np.concatenate([self.q, self.load, self.force])

    @classmethod
    def from_features(cls, time: float, features: np.ndarray) -> HapticSample:
        """Build a sample from a (6,) feature row."""
        f = np.asarray(features, dtype=np.float64)
        if f.shape != (6,):
            raise ValueError(f"features must have shape (6,), got {f.shape}")
        return cls(time=float(time), q=f[0:2], load=f[2:4], force=f[4:6])


class EpisodeEnded(RuntimeError):
    """Raised by `Hand.apply` once the episode is over (object dropped or overload stop).

    Attributes:
        reason: ``drop`` or ``load`` (the `Episode.end_reason` vocabulary).
    """

    def __init__(self, reason: str, message: str = ""):
        self.reason = reason
        super().__init__(message or f"episode ended: {reason}")


class Hand(abc.ABC):
    """A two-finger underactuated hand: grasp, read haptics, apply actuator increments.

    Every backend reports features in the published data's units so all downstream code is the
    same for simulation, hardware and replay. Actions are (2,) set-point increments per step.
    """

    #: Per-step action bounds (normalised actuator units), like the published data.
    action_low: np.ndarray = np.array([-0.015, -0.015])
    action_high: np.ndarray = np.array([0.02, 0.02])

    @abc.abstractmethod
    def grasp(self) -> HapticSample:
        """Close the fingers on the object (to the closing-load threshold); start an episode."""

    @abc.abstractmethod
    def read(self) -> HapticSample:
        """The latest synchronised sample."""

    @abc.abstractmethod
    def apply(self, action: np.ndarray) -> HapticSample:
        """Apply one (2,) actuator increment (clipped to the bounds), advance one control step.

        Returns:
            The sample after the step.

        Raises:
            EpisodeEnded: the object dropped or a load passed the overload limit.
        """

    @abc.abstractmethod
    def release(self) -> None:
        """Open the fingers (ends the episode)."""

    def close(self) -> None:  # noqa: B027 - optional hook, most backends have nothing to free
        """Free the backend's resources (ports, simulators). Safe to call twice."""

    def true_pose(self) -> np.ndarray | None:
        """(3,) true object pose ``[x_mm, y_mm, theta_rad]`` where the backend knows it."""
        return None

    @property
    def end_reason(self) -> str | None:
        """``drop`` / ``load`` once the episode has ended, else ``None``."""
        return None

    def clip_action(self, action: np.ndarray) -> np.ndarray:
        """Check the (2,) shape and clip to the action bounds."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a}")
        return np.clip(a, self.action_low, self.action_high)

    def __enter__(self) -> Hand:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
