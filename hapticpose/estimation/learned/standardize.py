"""`Standardizer`: per-column affine scaling fitted on training rows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hapticpose.estimation.learned.arrays import ModelInputError


@dataclass
class Standardizer:
    """Per-column affine scaling ``(x - mean) / scale`` fitted on training rows.

    Attributes:
        mean: (d,) column means.
        scale: (d,) column standard deviations (floored so constant columns stay finite);
            finite and > 0, checked on construction (a zero scale would give inf inputs).
    """

    mean: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        mean, scale = np.asarray(self.mean), np.asarray(self.scale)
        if mean.shape != scale.shape or mean.ndim != 1:
            raise ModelInputError(f"Standardizer mean {mean.shape} and scale {scale.shape} "
                                  f"must be two (d,) arrays")
        if not (np.isfinite(mean).all() and np.isfinite(scale).all() and (scale > 0).all()):
            raise ModelInputError("Standardizer needs a finite mean and a finite scale > 0")

    @classmethod
    def fit(cls, rows: np.ndarray, floor: float = 1e-6) -> Standardizer:
        """Fit on (N, d) rows."""
        rows = np.asarray(rows, dtype=np.float64).reshape(-1, np.shape(rows)[-1])
        return cls(rows.mean(axis=0), np.maximum(rows.std(axis=0), floor))

    def transform(self, x: np.ndarray) -> np.ndarray:
        """Scale an array whose last axis has d columns."""
        return (x - self.mean) / self.scale

    def inverse(self, z: np.ndarray) -> np.ndarray:
        """Undo `transform`."""
        return z * self.scale + self.mean
