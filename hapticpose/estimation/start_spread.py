"""Where a model set's labelled episodes start, and what that says about its calibration.

Without the glance most of the fused estimate's error is an offset each episode keeps: Γ cannot
see where in the grasp the object sits, so its error follows the start pose's deviation from the
usual grasp. The calibration is fitted on the validation role, a few dozen episodes whose start
poses may be bunched more tightly, or spread more widely, than the set's grasps in general. The
start poses of every labelled episode the set was made from (its train, critic and validation
roles: labels alone, no network evaluated) measure that spread far better. Per axis, the
calibration episodes' mean normalised error is regressed on their start deviation,
n̄_e ≈ α + β d_e (row-weighted least squares), and the normalised squared error expected on the
population of grasps is

    NEES_pop ≈ NEES_cal − E_cal[(α + β d)²] + E_pop[(α + β d)²]

(row-weighted means over episodes); the covariance is scaled by NEES_pop / NEES_cal. Where the
start does not explain the error (β ≈ 0, or with the glance, which fixes the offset) the factor
is 1; where the calibration episodes started as the population does, it is 1 too.

Shapes: ``starts`` (N, 3) [x_mm, y_mm, θ_rad], ``rows`` (N,); one axis's stacked rows (R, T).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle

#: fewest calibration episodes the regression on the start deviation is fitted on
MIN_EPISODES = 4

__all__ = ["MIN_EPISODES", "StartSpread", "spread_factor"]


@dataclass(frozen=True)
class StartSpread:
    """The true first poses of a population of labelled episodes.

    Attributes:
        starts: (N, 3) first true pose of each episode [x_mm, y_mm, θ_rad].
        rows: (N,) rows of each episode (the weight of its start in row-weighted means).
    """

    starts: np.ndarray
    rows: np.ndarray

    def __post_init__(self) -> None:
        starts = np.asarray(self.starts, dtype=np.float64)
        rows = np.asarray(self.rows, dtype=np.float64)
        if starts.ndim != 2 or starts.shape[1] != 3 or rows.shape != (starts.shape[0],) \
                or starts.shape[0] == 0:
            raise ValueError(f"StartSpread: need starts (N, 3) and rows (N,), N >= 1; got "
                             f"{starts.shape} and {rows.shape}")
        if not (np.isfinite(starts).all() and np.all(rows > 0)):
            raise ValueError("StartSpread: starts must be finite and rows > 0")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "rows", rows)

    @classmethod
    def of(cls, episodes: Sequence[Episode]) -> StartSpread:
        """The start poses of the labelled ones among ``episodes``."""
        labelled = [ep for ep in episodes if ep.pose is not None]
        if not labelled:
            raise ValueError("StartSpread: no labelled episode")
        return cls(np.array([ep.pose[0] for ep in labelled]),
                   np.array([len(ep) for ep in labelled]))

    @property
    def center(self) -> np.ndarray:
        """(3,) row-weighted mean start [mm, mm, rad] (θ: the circular mean)."""
        w = self.rows / self.rows.sum()
        xy = w @ self.starts[:, :2]
        theta = np.arctan2(w @ np.sin(self.starts[:, 2]), w @ np.cos(self.starts[:, 2]))
        return np.array([xy[0], xy[1], theta])

    def deviation(self, value: np.ndarray, axis: int) -> np.ndarray:
        """Start values of one axis minus the population's centre (θ wrapped), same shape."""
        d = np.asarray(value, dtype=np.float64) - self.center[axis]
        return wrap_angle(d) if axis == 2 else d


def spread_factor(normalised_error: np.ndarray, valid: np.ndarray, start_value: np.ndarray,
                  axis: int, population: StartSpread) -> tuple[float, dict[str, Any]]:
    """Variance factor for one axis that carries a calibration to the population's starts.

    Args:
        normalised_error: (R, T) signed error of the estimate over its standard deviation, one
            stacked row per calibration episode.
        valid: (R, T) real steps.
        start_value: (R,) true start value of each row's episode (this axis's unit).
        axis: 0, 1, 2 for x, y, θ.
        population: the start poses of the population.

    Returns:
        ``(factor, report)``: NEES_pop / NEES_cal (1 with fewer than `MIN_EPISODES` episodes or
        starts that do not vary), and the regression's α, β and the two E[(α + β d)²].
    """
    n = np.asarray(normalised_error, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    steps = valid.sum(axis=1).astype(np.float64)
    keep = steps > 0
    report: dict[str, Any] = {"episodes": int(keep.sum())}
    if keep.sum() < MIN_EPISODES:
        return 1.0, report
    sq = np.where(valid, n, 0.0)
    nees_cal = float((sq ** 2).sum() / steps.sum())
    mean_error = sq[keep].sum(axis=1) / steps[keep]
    w = steps[keep] / steps[keep].sum()
    d = population.deviation(np.asarray(start_value, dtype=np.float64)[keep], axis)
    d_mean = float(w @ d)
    d_var = float(w @ (d - d_mean) ** 2)
    beta = 0.0 if d_var <= 1e-12 * max(1.0, d_mean ** 2) else \
        float(w @ ((d - d_mean) * (mean_error - w @ mean_error))) / d_var
    alpha = float(w @ mean_error) - beta * d_mean
    d_pop = population.deviation(population.starts[:, axis], axis)
    w_pop = population.rows / population.rows.sum()
    explained_cal = float(w @ (alpha + beta * d) ** 2)
    explained_pop = float(w_pop @ (alpha + beta * d_pop) ** 2)
    # ≥ explained_pop / nees_cal: the fitted offsets hold no more than the errors they fit
    factor = (nees_cal - explained_cal + explained_pop) / nees_cal if nees_cal > 0 else 1.0
    if not factor > 0:
        factor = 1.0
    report.update({"alpha": alpha, "beta": beta, "explained_calibration": explained_cal,
                   "explained_population": explained_pop, "nees_calibration": nees_cal,
                   "factor": factor})
    return float(factor), report
