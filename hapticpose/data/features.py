"""Feature combinations 1–9 of the paper's Table I, by number and by name."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hapticpose.data.episode import FEATURE_NAMES, Episode

ANGLES = (0, 1)
LOADS = (2, 3)
FORCES = (4, 5)


@dataclass(frozen=True)
class FeatureSet:
    """A selection of haptic feature columns, optionally with the initial glance.

    Attributes:
        number: the paper's combination number (1–9).
        name: e.g. ``angles+loads+forces+glance``.
        columns: indices into the (T, 6) feature array ``[q1, q2, L1, L2, F1, F2]``.
        glance: whether the true pose at row 0 is an input.
    """

    number: int
    name: str
    columns: tuple[int, ...]
    glance: bool

    @property
    def column_names(self) -> tuple[str, ...]:
        """Names of the selected feature columns."""
        return tuple(FEATURE_NAMES[c] for c in self.columns)

    @property
    def width(self) -> int:
        """Number of haptic columns (without the glance)."""
        return len(self.columns)

    def select(self, features: np.ndarray) -> np.ndarray:
        """Pick this set's columns.

        Args:
            features: (T, 6) haptic features.

        Returns:
            (T, width) array.
        """
        features = np.asarray(features)
        if features.ndim != 2 or features.shape[1] != len(FEATURE_NAMES):
            raise ValueError(f"features must have shape (T, 6), got {features.shape}")
        return features[:, list(self.columns)]

    def of(self, episode: Episode) -> np.ndarray:
        """This set's (T, width) columns of an episode."""
        return self.select(episode.features)


def _make(number: int, parts: tuple[str, ...], glance: bool) -> FeatureSet:
    groups = {"angles": ANGLES, "loads": LOADS, "forces": FORCES}
    cols = tuple(c for p in parts for c in groups[p])
    name = "+".join(parts + (("glance",) if glance else ()))
    return FeatureSet(number, name, cols, glance)


FEATURE_SETS: dict[int, FeatureSet] = {
    fs.number: fs for fs in (
        _make(1, ("loads",), False),
        _make(2, ("forces",), False),
        _make(3, ("loads", "forces"), False),
        _make(4, ("angles",), False),
        _make(5, ("angles", "loads"), False),
        _make(6, ("angles", "forces"), False),
        _make(7, ("angles", "loads", "forces"), False),
        _make(8, ("angles", "loads"), True),
        _make(9, ("angles", "loads", "forces"), True),
    )
}


def feature_set(key: int | str) -> FeatureSet:
    """Look a feature set up by number (``7``, ``"7"``) or name (``"angles+loads+forces"``).

    Raises:
        KeyError: no such set (the message lists the valid ones).
    """
    if isinstance(key, int) or (isinstance(key, str) and key.strip().isdigit()):
        num = int(key)
        if num in FEATURE_SETS:
            return FEATURE_SETS[num]
    else:
        for fs in FEATURE_SETS.values():
            if fs.name == str(key).strip().lower():
                return fs
    valid = ", ".join(f"{n} ({fs.name})" for n, fs in FEATURE_SETS.items())
    raise KeyError(f"unknown feature set {key!r}; valid: {valid}")
