"""θ hypotheses: when the haptics cannot tell θ from θ + 2π/K, keep K hypotheses, not one wide θ.

A symmetric object (the ellipse's 180°) feels the same in a grasp at θ and at θ + π, so the
observation model's θ is right up to a turn of 2π/K that stays the same through an episode (the
grasp decides it). One Gaussian θ can only cover that by being as wide as the circle. The model
here keeps the structure instead: an episode has one latent hypothesis k ∈ {0 … K−1}, drawn with
prior π_k, and given k the observation model's θ error is

    e_t − o_k ~ (1 − u) · N(0, (c σ_t)²) + u · U(−π, π),      o_k = 2π k / K  (wrapped),

with σ_t the critic's θ standard deviation, c the within-hypothesis scale and u the share of rows
whose θ is unrelated to the truth. Within a hypothesis the error is largely an offset that stays
through the episode: ``constant_share`` is the share of (c σ)² that is episode-constant (the
between-episode variance of the inlier rows' mean normalised error over the total). ``(π, c, u)``
are fitted by EM over the validation episodes, the constant share after it, and
the order K is chosen by the held-out log-likelihood of whole episodes (episode-wise cross-fit):
K = 1 (one hypothesis) whenever the second one does not predict better. The particle filter's
``pf-modes`` backend carries each particle's hypothesis
(`hapticpose.estimation.filters.particle_modes`).

Shapes: per-episode ``(T,)`` residuals [rad] and critic σ [rad]; lists of them over episodes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hapticpose.data.episode import wrap_angle

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class ThetaHypotheses:
    """K θ hypotheses of an episode, fitted on a model set's validation role.

    Attributes:
        prior: (K,) prior probability of each hypothesis (sums to 1); hypothesis k sits at the
            offset 2π k / K from the observation model's θ.
        theta_scale: c, the observation model's θ error within a hypothesis over the critic's σ.
        outlier: u, the share of rows whose θ is unrelated to the truth (in [0, 1)).
        constant_share: share of the within-hypothesis variance that is constant over an
            episode (in [0, 1)).
    """

    prior: tuple[float, ...]
    theta_scale: float
    outlier: float = 0.0
    constant_share: float = 0.0

    def __post_init__(self) -> None:
        prior = tuple(float(p) for p in np.atleast_1d(np.asarray(self.prior, dtype=np.float64)))
        if (len(prior) < 1 or not all(math.isfinite(p) and p >= 0 for p in prior)
                or abs(sum(prior) - 1.0) > 1e-6):
            raise ValueError(f"theta_hypotheses.prior must be probabilities summing to 1, got "
                             f"{self.prior!r}")
        if not (math.isfinite(self.theta_scale) and self.theta_scale > 0):
            raise ValueError(f"theta_hypotheses.theta_scale must be > 0, got {self.theta_scale!r}")
        if not (math.isfinite(self.outlier) and 0 <= self.outlier < 1):
            raise ValueError(f"theta_hypotheses.outlier must be in [0, 1), got {self.outlier!r}")
        if not (math.isfinite(self.constant_share) and 0 <= self.constant_share < 1):
            raise ValueError(f"theta_hypotheses.constant_share must be in [0, 1), got "
                             f"{self.constant_share!r}")
        object.__setattr__(self, "prior", prior)

    @property
    def order(self) -> int:
        """K, the number of hypotheses."""
        return len(self.prior)

    @property
    def offsets_rad(self) -> np.ndarray:
        """(K,) offsets o_k = 2π k / K, wrapped to [−π, π)."""
        return hypothesis_offsets(self.order)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (as a model set's calibration stores it)."""
        return {"prior": [float(p) for p in self.prior], "theta_scale": float(self.theta_scale),
                "outlier": float(self.outlier), "constant_share": float(self.constant_share)}

    @classmethod
    def from_dict(cls, values: Any) -> ThetaHypotheses:
        """Inverse of `to_dict`; a missing or unknown key is a ``ValueError`` naming it."""
        if not isinstance(values, dict):
            raise ValueError(f"theta_hypotheses must be a mapping, got {type(values).__name__}")
        unknown = set(values) - {"prior", "theta_scale", "outlier", "constant_share"}
        if unknown:
            raise ValueError(f"theta_hypotheses: unknown key(s) {', '.join(sorted(unknown))}")
        try:
            return cls(prior=tuple(values["prior"]), theta_scale=float(values["theta_scale"]),
                       outlier=float(values.get("outlier", 0.0)),
                       constant_share=float(values.get("constant_share", 0.0)))
        except KeyError as exc:
            raise ValueError(f"theta_hypotheses: missing key {exc.args[0]!r}") from None
        except TypeError as exc:
            raise ValueError(f"theta_hypotheses: {exc}") from None


def hypothesis_offsets(order: int) -> np.ndarray:
    """(K,) θ offsets o_k = 2π k / K of K hypotheses, wrapped to [−π, π) [rad]."""
    return wrap_angle(2.0 * np.pi * np.arange(order) / order)


def row_log_likelihoods(residual_rad: np.ndarray, sigma_rad: np.ndarray, order: int,
                        theta_scale: float, outlier: float) -> np.ndarray:
    """(T, K) log p(e_t | hypothesis k) of one episode's θ residuals e = wrap(z_θ − θ_true).

    Args:
        residual_rad: (T,) observation-model θ minus the true θ.
        sigma_rad: (T,) critic θ standard deviations (> 0).
        order: K.
        theta_scale: c.
        outlier: u.
    """
    return _row_terms(residual_rad, sigma_rad, order, theta_scale, outlier)[2]


def _row_terms(residual_rad: np.ndarray, sigma_rad: np.ndarray, order: int, theta_scale: float,
               outlier: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three (T, K) arrays: residuals, inlier log-density and row log-likelihood.

    The residuals turned back by each offset (wrapped), the log-density of the inlier part
    ((1 − u) N), and the whole row log-likelihood (`row_log_likelihoods`); (T, K) each.
    """
    e = np.asarray(residual_rad, dtype=np.float64)[:, None]
    offsets = hypothesis_offsets(order)[None, :]
    s = theta_scale * np.asarray(sigma_rad, dtype=np.float64)[:, None]
    r = wrap_angle(e - offsets)
    log_gauss = -0.5 * (r / s) ** 2 - np.log(s) - 0.5 * _LOG_2PI
    if outlier <= 0:
        return r, log_gauss, log_gauss
    log_inlier = math.log1p(-outlier) + log_gauss
    return r, log_inlier, np.logaddexp(log_inlier, math.log(outlier) - _LOG_2PI)


def _log_prior(hyp: ThetaHypotheses) -> np.ndarray:
    """(K,) log π (an empty hypothesis at a large negative number, not −inf)."""
    return np.log(np.maximum(np.asarray(hyp.prior), 1e-300))


def most_likely_hypothesis(residual_rad: np.ndarray, sigma_rad: np.ndarray,
                           hyp: ThetaHypotheses) -> int:
    """The hypothesis k that makes one episode's (T,) θ residuals most likely (prior included)."""
    rows = row_log_likelihoods(residual_rad, sigma_rad, hyp.order, hyp.theta_scale, hyp.outlier)
    return int(np.argmax(rows.sum(axis=0) + _log_prior(hyp)))


def episode_log_likelihood(residuals: Sequence[np.ndarray], sigmas: Sequence[np.ndarray],
                           hyp: ThetaHypotheses) -> np.ndarray:
    """(E,) log p(e_1..T) of each episode, its hypothesis unknown: log Σ_k π_k Π_t p(e_t | k)."""
    log_prior = _log_prior(hyp)
    out = np.empty(len(residuals))
    for i, (e, s) in enumerate(zip(residuals, sigmas, strict=True)):
        per_k = row_log_likelihoods(e, s, hyp.order, hyp.theta_scale, hyp.outlier).sum(axis=0)
        out[i] = float(np.logaddexp.reduce(log_prior + per_k))
    return out


def fit_order(residuals: Sequence[np.ndarray], sigmas: Sequence[np.ndarray], order: int, *,
              iterations: int = 60) -> ThetaHypotheses:
    """EM fit of ``(π, c, u)`` for a given K over episodes (each episode: one latent hypothesis).

    Args:
        residuals: per episode, (T,) wrapped θ residuals [rad].
        sigmas: per episode, (T,) critic σ [rad].
        order: K ≥ 1.
        iterations: EM iterations.
    """
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    e_all = np.concatenate(residuals)
    s_all = np.concatenate(sigmas)
    lengths = [len(e) for e in residuals]
    if e_all.size == 0:
        raise ValueError("no θ residuals to fit hypotheses on")
    # start: every hypothesis equally likely, c from the residuals folded onto the nearest offset
    offsets = hypothesis_offsets(order)
    folded = np.min(np.abs(wrap_angle(e_all[:, None] - offsets[None, :])), axis=1)
    hyp = ThetaHypotheses(prior=(1.0 / order,) * order,
                          theta_scale=max(float(np.sqrt(np.mean((folded / s_all) ** 2))), 1e-6),
                          outlier=0.05)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for _ in range(iterations):
        r, log_in, rows = _row_terms(e_all, s_all, order, hyp.theta_scale, hyp.outlier)
        # E-step: each episode's hypothesis, then each row's inlier share under it
        per_episode = np.add.reduceat(rows, starts[:-1], axis=0) + _log_prior(hyp)
        gamma = np.exp(per_episode - np.logaddexp.reduce(per_episode, axis=1, keepdims=True))
        g_rows = np.repeat(gamma, lengths, axis=0)                       # (N, K)
        inlier = np.exp(log_in - rows)                                    # (N, K) in [0, 1]
        # M-step
        prior = np.clip(gamma.mean(axis=0), 0.0, 1.0)
        weight = g_rows * inlier
        scale2 = float(np.sum(weight * (r / s_all[:, None]) ** 2) / max(np.sum(weight), 1e-300))
        outlier = float(np.clip(1.0 - np.sum(weight) / e_all.size, 1e-4, 0.5))
        hyp = ThetaHypotheses(prior=tuple(prior / prior.sum()),
                              theta_scale=max(math.sqrt(scale2), 1e-6), outlier=outlier)
    return replace(hyp, constant_share=_constant_share(residuals, sigmas, hyp))


def _constant_share(residuals: Sequence[np.ndarray], sigmas: Sequence[np.ndarray],
                    hyp: ThetaHypotheses) -> float:
    """Share of the within-hypothesis variance that is an episode's constant offset.

    Each episode is put in its most likely hypothesis; its inlier rows' normalised errors
    r / (c σ) give a mean and a variance; the share is the variance of the means (less their own
    sampling variance) over that plus the mean within-episode variance, in [0, 0.95].
    """
    offsets = hyp.offsets_rad
    means, within, counts = [], [], []
    for e, s in zip(residuals, sigmas, strict=True):
        k = most_likely_hypothesis(e, s, hyp)
        r = wrap_angle(e - offsets[k]) / (hyp.theta_scale * s)
        inlier = r[np.abs(r) <= 3.0]
        if inlier.size >= 2:
            means.append(float(inlier.mean()))
            within.append(float(inlier.var()))
            counts.append(inlier.size)
    if len(means) < 2:
        return 0.0
    w = float(np.mean(within))
    between = max(float(np.var(means)) - float(np.mean(np.asarray(within) / counts)), 0.0)
    return float(min(between / (between + w), 0.95)) if between + w > 0 else 0.0


def fit_theta_hypotheses(residuals: Sequence[np.ndarray], sigmas: Sequence[np.ndarray], *,
                         max_order: int = 2, folds: int = 2, seed: int = 0
                         ) -> tuple[ThetaHypotheses, dict[str, Any]]:
    """Choose K ≤ ``max_order`` by the held-out log-likelihood of whole episodes, then fit it.

    Episodes are split into ``folds`` (seeded); each K is fitted on all folds but one and scored
    on the one left out; the K with the highest total wins (ties: the smaller K), and is refitted
    on every episode.

    Args:
        residuals: per episode, (T,) wrapped θ residuals [rad] (observation model − truth).
        sigmas: per episode, (T,) critic θ σ [rad], > 0.
        max_order: the largest K tried.
        folds: episode-wise folds of the cross-fit (at most the number of episodes).
        seed: seed of the fold split.

    Returns:
        ``(hypotheses, report)``; report: ``{"order", "heldout_loglik_per_row": {K: value},
        "episodes", "rows"}``.

    With a single episode there is nothing to hold out: K = 1, fitted on it.

    Raises:
        ValueError: no episodes, mismatched shapes, or non-finite / non-positive σ.
    """
    residuals = [np.asarray(e, dtype=np.float64) for e in residuals]
    sigmas = [np.asarray(s, dtype=np.float64) for s in sigmas]
    if not residuals or len(residuals) != len(sigmas):
        raise ValueError(f"θ hypotheses need episodes of residuals and σ, got "
                         f"{len(residuals)} and {len(sigmas)}")
    for i, (e, s) in enumerate(zip(residuals, sigmas, strict=True)):
        if e.ndim != 1 or e.shape != s.shape:
            raise ValueError(f"episode {i}: residuals {e.shape} and σ {s.shape} must be the "
                             f"same (T,) shape")
        if not (np.isfinite(e).all() and np.isfinite(s).all() and (s > 0).all()):
            raise ValueError(f"episode {i}: residuals and σ must be finite, σ > 0")
    n = len(residuals)
    rows = sum(len(e) for e in residuals)
    if n < 2:  # no episode to hold out: one hypothesis, which needs no order test
        return fit_order(residuals, sigmas, 1), {
            "order": 1, "heldout_loglik_per_row": {}, "episodes": n, "rows": rows,
            "note": "one episode: the order test needs two"}
    folds = max(2, min(folds, n))
    fold_of = np.random.default_rng(seed).permutation(n) % folds
    heldout: dict[int, float] = {}
    for order in range(1, max_order + 1):
        total = 0.0
        for f in range(folds):
            train = [i for i in range(n) if fold_of[i] != f]
            test = [i for i in range(n) if fold_of[i] == f]
            hyp = fit_order([residuals[i] for i in train], [sigmas[i] for i in train], order)
            total += float(episode_log_likelihood([residuals[i] for i in test],
                                                  [sigmas[i] for i in test], hyp).sum())
        heldout[order] = total / rows
    best = max(heldout, key=lambda k: (heldout[k], -k))
    report = {"order": best, "heldout_loglik_per_row": {str(k): v for k, v in heldout.items()},
              "episodes": n, "rows": rows}
    return fit_order(residuals, sigmas, best), report


def hypotheses_of_stacked(arrays: Any, glance: bool, *, seed: int = 0) -> dict[str, Any]:
    """`fit_theta_hypotheses` on the θ rows of a calibration's stacked arrays in one glance mode.

    Args:
        arrays: `hapticpose.estimation.calibration_surrogate.StackedArrays` (its ``z``, ``r``
            (critic variances), ``truth``, ``valid``, ``axis`` and ``glance``).
        glance: the glance mode whose rows to use (the observation model's θ is the same in
            both unless the feature set takes the glance).
        seed: seed of the fold split.

    Returns:
        ``{"fit": ThetaHypotheses.to_dict(), **report}`` (the calibration's ``theta_hypotheses``).
    """
    residuals, sigmas = [], []
    for i in np.flatnonzero((arrays.axis == 2) & (arrays.glance == glance)):
        ok = arrays.valid[i] & np.isfinite(arrays.z[i]) & (arrays.r[i] > 0)
        residuals.append(wrap_angle(arrays.z[i, ok] - arrays.truth[i, ok]))
        sigmas.append(np.sqrt(arrays.r[i, ok]))
    hyp, report = fit_theta_hypotheses(residuals, sigmas, seed=seed)
    return {"fit": hyp.to_dict(), **report}


def hypothesis_corrected(arrays: Any, hyp: ThetaHypotheses) -> Any:
    """A copy of a calibration's stacked arrays with each θ row read under its own hypothesis.

    Each (episode, glance mode) θ row's measurements are turned back by the offset o_k of the
    hypothesis its true θ makes most likely (`row_log_likelihoods` with the prior), and the
    glance value moved to the new measurements' branch, so that a fit of the single-θ model on
    the result is the fit of the θ model within a hypothesis. With K = 1 the copy is equal.
    """
    z = arrays.z.copy()
    glance_value = arrays.glance_value.copy()
    offsets = hyp.offsets_rad
    for i in np.flatnonzero(arrays.axis == 2):
        ok = arrays.valid[i] & np.isfinite(arrays.z[i]) & (arrays.r[i] > 0)
        if not ok.any() or hyp.order == 1:
            continue
        k = most_likely_hypothesis(wrap_angle(arrays.z[i, ok] - arrays.truth[i, ok]),
                                   np.sqrt(arrays.r[i, ok]), hyp)
        z[i] = arrays.z[i] - offsets[k]
        first = int(arrays.first[i])
        if np.isfinite(z[i, first]):
            glance_value[i] = z[i, first] + wrap_angle(arrays.glance_value[i] - z[i, first])
    return replace(arrays, z=z, glance_value=glance_value)
