"""The start prior: where the object sits at an episode's first row, read from its first rows.

Without the glance, the estimators start from Γ's first measurement alone, and most of their
error is an offset each episode keeps: Γ cannot see where in the grasp the object sits. The first
few rows of haptics say something about it (the loads and finger forces of the grasp, and how they
change as the first actions move the object). The start prior is a ridge regression from the mean
of the first ``rows`` feature rows to the pose of row 0, with the variance of its own held-out
errors; the estimators fuse it as a prior on the first pose, as they fuse the glance, once those
rows have arrived (`FusedFilter` replays the rows before that). Everything in it is fitted by
code on labelled episodes (`fit_start_prior`): the number of rows and the ridge strength by
episode-wise cross-validation of the held-out log-likelihood of the start poses, candidates
including the plain population prior (intercept only).

It reads only the feature columns of the set's feature set (``columns``): a set trained on the
angles alone does not learn where the object starts from the loads.

Shapes: ``features`` (T, 6) as the episode files hold them; poses (3,) [mm, mm, rad].
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle

#: candidate numbers of first rows whose mean features the prior reads
START_ROWS_GRID = (1, 3, 5)
#: candidate ridge strengths (per episode, on standardised features); inf: the intercept alone
RIDGE_GRID = (1e-3, 1e-2, 1e-1, 1.0, float("inf"))
#: episode folds of the cross-validation
START_PRIOR_FOLDS = 5
#: fewer labelled episodes than this: no start prior (the held-out errors say too little)
MIN_START_PRIOR_EPISODES = 10
#: prior variance of a first pose nothing is known of [mm², rad²] (an axis the start prior is
#: not put on; a calibration row without the glance or a prior): uninformative
DIFFUSE_VARIANCE = 1e8
_N_FEATURES = 6


class StartPriorError(ValueError):
    """A start prior that cannot be fitted or read (one line naming the problem)."""


@dataclass(frozen=True)
class StartPrior:
    """A fitted start prior.

    Attributes:
        rows: how many first rows it reads (their mean features).
        columns: (C,) the feature columns it reads (the set's feature set's), C ≥ 1.
        feature_mean: (C,) standardisation centre of those mean features.
        feature_scale: (C,) their scale (> 0).
        weights: (3, C) ridge weights per pose axis (x mm, y mm, θ rad) on standardised features.
        intercept: (3,) the pose when the features are at their centre (θ: the population's
            circular mean start).
        variance: (3,) held-out variance of its errors per axis [mm², mm², rad²].
        ridge: the ridge strength it was fitted with (inf: the intercept alone).
        axes: (3,) the axes the estimators put it on; the others start diffuse, as without a
            prior (the calibration keeps an axis where the fused estimate is better with it).
    """

    rows: int
    columns: tuple[int, ...]
    feature_mean: tuple[float, ...]
    feature_scale: tuple[float, ...]
    weights: tuple[tuple[float, ...], ...]
    intercept: tuple[float, float, float]
    variance: tuple[float, float, float]
    ridge: float
    axes: tuple[bool, bool, bool] = (True, True, True)

    def __post_init__(self) -> None:
        cols = self.columns
        if not (isinstance(cols, tuple) and cols and all(isinstance(c, int) and 0 <= c < 6
                                                          for c in cols)
                and len(set(cols)) == len(cols)):
            raise StartPriorError(f"start prior: columns must be distinct feature columns 0–5, "
                                  f"got {cols!r}")
        C = len(cols)
        shapes = {"feature_mean": (C,), "feature_scale": (C,), "weights": (3, C),
                  "intercept": (3,), "variance": (3,)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape or not np.isfinite(value).all():
                raise StartPriorError(f"start prior: {name} must be {shape} finite numbers, got "
                                      f"shape {value.shape}")
        if not (isinstance(self.rows, int) and self.rows >= 1):
            raise StartPriorError(f"start prior: rows must be an integer >= 1, got {self.rows!r}")
        if min(self.feature_scale) <= 0 or min(self.variance) <= 0:
            raise StartPriorError("start prior: feature_scale and variance must be > 0")
        if not self.ridge > 0:
            raise StartPriorError(f"start prior: ridge must be > 0, got {self.ridge!r}")
        if len(self.axes) != 3 or not all(isinstance(a, bool) for a in self.axes):
            raise StartPriorError(f"start prior: axes must be 3 booleans, got {self.axes!r}")

    def predict(self, features: np.ndarray, gated: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray] | None:
        """The prior on row 0's pose from an episode's first rows.

        Args:
            features: (T, 6) feature rows (at least the first `rows`).
            gated: (T,) bool rows the gate flagged, or None.

        Returns:
            ``(mean (3,) θ wrapped, cov (3, 3) diagonal)`` (an axis not in `axes` gets the
            diffuse `DIFFUSE_VARIANCE`), or None when no axis carries it, fewer than `rows` rows
            are given or one of them is non-finite or gated (a bad row is never read).
        """
        f = np.asarray(features, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != _N_FEATURES:
            raise ValueError(f"start prior: features must have shape (T, 6), got {f.shape}")
        k = self.rows
        if not any(self.axes) or f.shape[0] < k \
                or not np.isfinite(f[:k, list(self.columns)]).all():
            return None
        if gated is not None and bool(np.asarray(gated[:k], dtype=bool).any()):
            return None
        x = (f[:k, list(self.columns)].mean(axis=0) - np.asarray(self.feature_mean)) \
            / np.asarray(self.feature_scale)
        mean = np.asarray(self.intercept) + np.asarray(self.weights) @ x
        mean[2] = float(wrap_angle(mean[2]))
        var = np.where(self.axes, np.asarray(self.variance, dtype=np.float64), DIFFUSE_VARIANCE)
        return mean, np.diag(var)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (the ``start_prior`` entry of ``calibration.json``)."""
        return {"rows": int(self.rows), "columns": [int(c) for c in self.columns],
                "feature_mean": [float(v) for v in self.feature_mean],
                "feature_scale": [float(v) for v in self.feature_scale],
                "weights": [[float(v) for v in row] for row in self.weights],
                "intercept": [float(v) for v in self.intercept],
                "variance": [float(v) for v in self.variance],
                "ridge": None if not np.isfinite(self.ridge) else float(self.ridge),
                "axes": [bool(a) for a in self.axes]}

    @classmethod
    def from_dict(cls, values: Any) -> StartPrior:
        """Inverse of `to_dict`; a missing or unknown key or a bad value is a `StartPriorError`."""
        keys = {"rows", "columns", "feature_mean", "feature_scale", "weights", "intercept",
                "variance", "ridge", "axes"}
        if not isinstance(values, Mapping) or set(values) != keys:
            got = sorted(values) if isinstance(values, Mapping) else type(values).__name__
            raise StartPriorError(f"start prior: expected the keys {sorted(keys)}, got {got}")
        try:
            ridge = float("inf") if values["ridge"] is None else float(values["ridge"])
            columns = values["columns"]
            return cls(rows=values["rows"],
                       columns=tuple(columns) if isinstance(columns, list) else columns,
                       feature_mean=tuple(float(v) for v in values["feature_mean"]),
                       feature_scale=tuple(float(v) for v in values["feature_scale"]),
                       weights=tuple(tuple(float(v) for v in row) for row in values["weights"]),
                       intercept=tuple(float(v) for v in values["intercept"]),
                       variance=tuple(float(v) for v in values["variance"]), ridge=ridge,
                       axes=tuple(values["axes"]) if isinstance(values["axes"], list)
                       else values["axes"])
        except (TypeError, ValueError) as exc:
            if isinstance(exc, StartPriorError):
                raise
            raise StartPriorError(f"start prior: {exc}") from exc


def start_prior_for(models: Any, fusion: Any, glance: np.ndarray | None) -> StartPrior | None:
    """The start prior an episode begins from, or None.

    The set's (`start_prior_of`), unless the glance is given or the fusion config switches it
    off (``FusionConfig.use_start_prior``).
    """
    if glance is not None or not fusion.use_start_prior:
        return None
    return start_prior_of(models)


def start_prior_of(models: Any) -> StartPrior | None:
    """The start prior in a model set's calibration (``calibration["start_prior"]``), or None.

    Parsed once per calibration dict (a replaced calibration is parsed again).

    Raises:
        StartPriorError: the entry is malformed.
    """
    entry = (getattr(models, "calibration", None) or {}).get("start_prior")
    if entry is None:
        return None
    cached = getattr(models, "_start_prior_parsed", None)
    if cached is None or cached[0] is not entry:
        cached = (entry, StartPrior.from_dict(entry))
        try:
            models._start_prior_parsed = cached
        except AttributeError:       # an object that takes no attributes: parsed each time
            pass
    return cached[1]


def _targets(episodes: Sequence[Episode]) -> tuple[np.ndarray, float]:
    """(E, 3) start poses with θ as its wrapped deviation from the circular mean, and that mean."""
    poses = np.array([ep.pose[0] for ep in episodes], dtype=np.float64)
    centre = float(np.arctan2(np.sin(poses[:, 2]).mean(), np.cos(poses[:, 2]).mean()))
    poses[:, 2] = wrap_angle(poses[:, 2] - centre)
    return poses, centre


def _fit(X: np.ndarray, Y: np.ndarray, ridge: float
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(mean (6,), scale (6,), weights (3, 6), intercept (3,)) of a ridge fit on (E, 6) → (E, 3)."""
    mu = X.mean(axis=0)
    sd = X.std(axis=0)
    sd = np.where(sd > 1e-9, sd, 1.0)     # a constant column carries nothing: left unscaled
    if not np.isfinite(ridge):
        return mu, sd, np.zeros((3, X.shape[1])), Y.mean(axis=0)
    A = (X - mu) / sd
    W = np.linalg.solve(A.T @ A + ridge * len(X) * np.eye(X.shape[1]), A.T @ (Y - Y.mean(axis=0)))
    return mu, sd, W.T, Y.mean(axis=0)


def _predict(fit: tuple[np.ndarray, ...], X: np.ndarray) -> np.ndarray:
    mu, sd, W, b = fit
    return b + ((X - mu) / sd) @ W.T


def _first_rows(episodes: Sequence[Episode], k: int, cols: Sequence[int]
                ) -> tuple[list[Episode], np.ndarray]:
    """The episodes whose first ``k`` rows are finite in ``cols``, and (E, C) their means."""
    usable = [ep for ep in episodes if len(ep) >= k and np.isfinite(ep.features[:k, cols]).all()]
    X = np.array([ep.features[:k, cols].mean(axis=0) for ep in usable]).reshape(len(usable),
                                                                              len(cols))
    return usable, X


def _folds(n: int, folds: int) -> np.ndarray:
    """(n,) fold of each episode: dealt round-robin in the given (content-hash) order."""
    return np.arange(n) % max(min(int(folds), n), 2)


def fit_start_prior(episodes: Sequence[Episode], *, floor_sigma: Sequence[float],
                    columns: Sequence[int] = tuple(range(_N_FEATURES)),
                    rows_grid: Sequence[int] = START_ROWS_GRID,
                    ridge_grid: Sequence[float] = RIDGE_GRID, folds: int = START_PRIOR_FOLDS
                    ) -> tuple[StartPrior, dict[str, Any]]:
    """Fit the start prior on labelled episodes, choosing rows and ridge by cross-validation.

    The episodes are put in content-hash order and dealt into ``folds`` folds. For every
    candidate (rows, ridge), each fold's start poses are predicted by a fit on the others; the
    per-axis variance of those held-out errors (floored at ``floor_sigma``²) scores every held-out
    start by its Gaussian log-likelihood. The candidate with the highest sum is refitted on all the
    episodes and keeps its held-out variance.

    Args:
        episodes: labelled episodes (a true pose), each at least as long as the largest rows
            candidate it is scored for (shorter ones only count for fewer rows).
        floor_sigma: (3,) smallest standard deviation of the prior [mm, mm, rad] (the glance's:
            the prior is never tighter than a look at the object).
        columns: the feature columns it may read (the set's feature set's).
        rows_grid: candidate numbers of first rows.
        ridge_grid: candidate ridge strengths (inf: the intercept alone, the population prior).
        folds: episode folds.

    Returns:
        ``(prior, report)``; the report lists every candidate's held-out log-likelihood per
        episode and the choice.

    Raises:
        StartPriorError: fewer than `MIN_START_PRIOR_EPISODES` labelled episodes.
    """
    eps = sorted((ep for ep in episodes if ep.pose is not None and len(ep) >= 1),
                 key=lambda ep: ep.content_hash)
    if len(eps) < MIN_START_PRIOR_EPISODES:
        raise StartPriorError(f"start prior: needs at least {MIN_START_PRIOR_EPISODES} labelled "
                              f"episodes, got {len(eps)}")
    floor = np.square(np.asarray(floor_sigma, dtype=np.float64))
    cols = [int(c) for c in columns]
    rows_ok = [k for k in rows_grid if sum(len(ep) >= k for ep in eps) >= MIN_START_PRIOR_EPISODES]
    candidates = []
    for k in rows_ok:
        usable, X = _first_rows(eps, k, cols)
        Y, _ = _targets(usable)
        fold = _folds(len(usable), folds)
        for ridge in ridge_grid:
            held = np.empty_like(Y)
            for f in np.unique(fold):
                held[fold == f] = _predict(_fit(X[fold != f], Y[fold != f], ridge), X[fold == f])
            err = held - Y
            err[:, 2] = wrap_angle(err[:, 2])
            var = np.maximum((err ** 2).mean(axis=0), floor)
            loglik = -0.5 * (err ** 2 / var + np.log(2 * np.pi * var)).sum(axis=1)
            candidates.append({"rows": int(k), "ridge": None if not np.isfinite(ridge)
                               else float(ridge), "episodes": len(usable),
                               "heldout_loglik_per_episode": float(loglik.mean()),
                               "heldout_rmse": [float(v) for v in np.sqrt((err ** 2).mean(0))],
                               "_var": var, "_ridge": float(ridge)})
    best = max(candidates, key=lambda c: c["heldout_loglik_per_episode"])
    k = best["rows"]
    usable, X = _first_rows(eps, k, cols)
    Y, centre = _targets(usable)
    mu, sd, W, b = _fit(X, Y, best["_ridge"])
    b = b.copy()
    b[2] = float(wrap_angle(b[2] + centre))
    prior = StartPrior(rows=int(k), columns=tuple(cols), feature_mean=tuple(mu),
                       feature_scale=tuple(sd), weights=tuple(tuple(r) for r in W),
                       intercept=tuple(b), variance=tuple(float(v) for v in best["_var"]),
                       ridge=best["_ridge"])
    report = {"episodes": len(eps), "folds": int(folds), "chosen": {"rows": best["rows"],
                                                                    "ridge": best["ridge"]},
              "rule": "the (rows, ridge) with the highest held-out log-likelihood of the start "
                      "poses over episode folds (ridge null: the intercept alone)",
              "candidates": [{k2: v for k2, v in c.items() if not k2.startswith("_")}
                             for c in candidates]}
    return prior, report


def cross_fitted_priors(prior: StartPrior, population: Sequence[Episode],
                        episodes: Sequence[Episode], *, folds: int = START_PRIOR_FOLDS
                        ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The prior of each episode as an estimator meeting it for the first time would have it.

    An episode the prior was fitted on (in ``population``) gets the prediction of a fit with the
    same rows and ridge on the population's other folds (`fit_start_prior`'s folds), so the
    calibration sees the prior's errors on new episodes; any other episode gets ``prior``'s own.

    Returns:
        content hash → ``(mean (3,), variance (3,))``; episodes whose first rows are unusable are
        left out (no prior).
    """
    k, cols = prior.rows, list(prior.columns)
    pop, X = _first_rows(sorted((ep for ep in population if ep.pose is not None),
                                key=lambda ep: ep.content_hash), k, cols)
    index = {ep.content_hash: i for i, ep in enumerate(pop)}
    var = np.asarray(prior.variance, dtype=np.float64)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    fold_fits: dict[int, Any] = {}
    fold = _folds(len(pop), folds) if pop else np.zeros(0, dtype=int)
    if pop:
        Y, centre = _targets(pop)
    for ep in episodes:
        if len(ep) < k or not np.isfinite(ep.features[:k, cols]).all():
            continue
        i = index.get(ep.content_hash)
        if i is None:
            predicted = prior.predict(ep.features)
            if predicted is not None:
                out[ep.content_hash] = (predicted[0], var.copy())
            continue
        f = int(fold[i])
        if f not in fold_fits:
            fold_fits[f] = _fit(X[fold != f], Y[fold != f], prior.ridge)
        mean = _predict(fold_fits[f], X[i:i + 1])[0]
        mean[2] = float(wrap_angle(mean[2] + centre))
        out[ep.content_hash] = (mean, var.copy())
    return out


__all__ = ["DIFFUSE_VARIANCE", "MIN_START_PRIOR_EPISODES", "RIDGE_GRID", "START_PRIOR_FOLDS",
           "START_ROWS_GRID", "StartPrior", "StartPriorError", "cross_fitted_priors",
           "fit_start_prior", "start_prior_for", "start_prior_of"]
