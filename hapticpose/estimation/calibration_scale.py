"""Fit the residual scale (`hapticpose.estimation.residual_scale`) with the rest of the calibration.

At the fitted fusion parameters, the surrogate's estimate of every stacked row gives the
normalised residuals ε² of the measurements and the error of the estimate. Per axis and per
candidate time constant τ, ``(c, b)`` of log λ = c + b · log((1 + S)/(1 + W)) maximise the
log-likelihood of the true pose under N(estimate, λ · var) — a convex problem (a Gamma
regression of e²/var on the feature), with b kept in [0, 1]: 0 is a constant scale, 1 the
discounted moment estimate of the noise scale itself. The τ of the highest log-likelihood is
kept. The law is used only if, fitted with each fold of the episodes left out in turn, it
predicts the left-out episodes better than a constant scale does; otherwise b = 0. The same
episode-wise cross-fit then raises c by how much the fit understates the error of episodes it has
not seen, as `crossfit_inflation` does for the noise variances, and, given the start poses of
every labelled episode the set was made from, by
how much more (or less) widely those start than the calibration episodes
(`hapticpose.estimation.start_spread`).

Where Γ is an ensemble, each axis's law is then offered a second regressor, the discounted
log mean of its members' disagreement on the position (`_fit_spread`): the same Gamma
regression with the residual slope held, kept where the same cross-fit shows it helps (offered
where every fold holds two episodes or more).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hapticpose.data.episode import wrap_angle
from hapticpose.estimation.calibration_surrogate import StackedArrays, kalman_rows, truth_error
from hapticpose.estimation.residual_scale import (
    ResidualScale,
    discounted_sums,
    residual_feature,
    spread_feature,
)
from hapticpose.estimation.start_spread import StartSpread, spread_factor

#: fewest episodes an episode-wise cross-fit runs on (two halves of at least two); with
#: fewer, nothing measures how much the fit understates the error of unseen episodes
CROSSFIT_MIN_EPISODES = 4
#: folds of the residual scale's episode-wise cross-fit: each fit leaves out about a fifth of the
#: episodes, so what it measures is the optimism of a fit close to the full one (two halves
#: measure a fit on half the episodes, whose optimism differs from the full fit's)
CROSSFIT_FOLDS = 5
#: how the cross-fit's held-out episodes are pooled into one inflation (`_cross_fit`)
CROSSFIT_POOLINGS = ("episodes", "pooled")
#: the default of those: the published objects' test roles ask for the width it gives
CROSSFIT_POOLING = CROSSFIT_POOLINGS[0]
#: candidate time constants of the residuals' discounting, seconds
TAU_GRID_S = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
#: range of the slope b: 0 is a constant scale, 1 the discounted moment estimate of the noise
#: scale itself; outside it λ would fall as the residuals grow, or over-react to them
SLOPE_BOUNDS = (0.0, 1.0)
#: range of the members' spread's slope b^s: 0 leaves it out, 2 is a fused error whose standard
#: deviation is proportional to the spread; a negative one would narrow the covariance where
#: Γ's members part
SPREAD_SLOPE_BOUNDS = (0.0, 2.0)


def _features(arrays: StackedArrays, mean: np.ndarray, m: np.ndarray, tau_s: float,
              smooth: bool) -> np.ndarray:
    """(R, T) log((1 + S)/(1 + W)) of every stacked row at one τ."""
    diff = arrays.z - mean
    theta = arrays.axis == 2
    diff[theta] = wrap_angle(diff[theta])
    eps = np.where(arrays.valid, diff ** 2 / (m[:, None] * arrays.r), np.nan)
    decay = np.exp(-arrays.dt / tau_s)
    S, W = discounted_sums(eps.T, decay.T, two_sided=smooth)
    return residual_feature(S, W).T


def _spread_features(arrays: StackedArrays, tau_s: float, smooth: bool, ref_mm: float
                     ) -> np.ndarray:
    """(R, T) log((s_ref + S)/(1 + W)) of the members' spread of every stacked row at one τ."""
    S, W = discounted_sums(arrays.spread.T, np.exp(-arrays.dt / tau_s).T, two_sided=smooth)
    return spread_feature(S, W, ref_mm).T


def fit_log_scale(feature: np.ndarray, ratio: np.ndarray,
                  slope_bounds: tuple[float, float] = SLOPE_BOUNDS) -> tuple[np.ndarray, float]:
    """``(c, b)`` maximising Σ −½ (c + b f + ratio e^{−c − b f}) with b in ``slope_bounds``.

    For a given b the best c is log mean(ratio e^{−b f}); the profile in b is convex (the
    objective is jointly convex), so a golden-section search over the bounds finds the optimum.

    Args:
        feature: (n,) f per row.
        ratio: (n,) e² / var per row.
        slope_bounds: the range of b (0: a constant scale; 1: λ follows the discounted mean of
            ε² itself, the moment estimate).

    Returns:
        ``((c, b), log-likelihood per row without its constant)``.
    """
    f = np.asarray(feature, dtype=np.float64)
    r = np.asarray(ratio, dtype=np.float64)
    f_mean = float(np.mean(f))
    shift = float(np.max(-f)) if f.size else 0.0     # keeps the exponentials in range

    def intercept(b: float) -> float:
        return float(np.log(max(np.mean(r * np.exp(-b * f - b * shift)), 1e-300))) + b * shift

    def nll(b: float) -> float:
        return intercept(b) + b * f_mean

    lo, hi = (float(v) for v in slope_bounds)
    golden = (np.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - golden * (hi - lo), lo + golden * (hi - lo)
    v1, v2 = nll(x1), nll(x2)
    for _ in range(60):
        if v1 <= v2:
            hi, x2, v2 = x2, x1, v1
            x1 = hi - golden * (hi - lo)
            v1 = nll(x1)
        else:
            lo, x1, v1 = x1, x2, v2
            x2 = lo + golden * (hi - lo)
            v2 = nll(x2)
    candidates = [slope_bounds[0], slope_bounds[1], 0.5 * (lo + hi)]
    b = min(candidates, key=nll)
    return np.array([intercept(b), b]), -0.5 * (nll(b) + 1.0)


def best_time_constant(features: dict[float, np.ndarray], ratio: np.ndarray,
                       slope_bounds: tuple[float, float] = SLOPE_BOUNDS
                       ) -> tuple[float, np.ndarray]:
    """The τ whose feature `fit_log_scale` fits best, and its ``(c, b)``.

    Args:
        features: τ → (n,) the feature per row at that τ (the first of equal fits wins).
        ratio: (n,) e² / var per row.
        slope_bounds: the range of b.
    """
    best = None
    for tau, f in features.items():
        coef, ll = fit_log_scale(f, ratio, slope_bounds=slope_bounds)
        if best is None or ll > best[2]:
            best = (tau, coef, ll)
    return best[0], best[1]


def episode_folds(episode: np.ndarray, folds: int = CROSSFIT_FOLDS) -> np.ndarray:
    """(R,) fold of each row: the episodes, in order of their index, dealt round-robin.

    ``min(folds, n // 2)`` folds for n episodes, so every fold holds at least two episodes and
    every row of an episode is in its episode's fold.

    Args:
        episode: (R,) episode index of each row.
        folds: the folds wanted.
    """
    ids, inverse = np.unique(np.asarray(episode), return_inverse=True)
    k = max(min(int(folds), ids.size // 2), 1)
    return (np.arange(ids.size) % k)[inverse]


def _cross_fit(episode: np.ndarray, valid: np.ndarray, feature: np.ndarray,
               ratio: np.ndarray, folds: int = CROSSFIT_FOLDS, pooling: str = CROSSFIT_POOLING,
               bounds: tuple[float, float] = SLOPE_BOUNDS
               ) -> tuple[float, dict[bool, float]] | None:
    """Episode-wise cross-fit of one axis: the law against a constant scale, and the inflation.

    The episodes are dealt into ``folds`` folds (`episode_folds`); on the other folds
    both the law (b in `SLOPE_BOUNDS`) and a constant scale (b = 0) are fitted once and score
    the fold's episodes.

    Args:
        episode: (R,) episode of each stacked row of this axis.
        valid: (R, T) real steps.
        feature: (R, T) the residual feature at the chosen τ.
        ratio: (R, T) e² / var.
        folds: the folds wanted.
        bounds: the range of the law's slope (the constant's is 0).
        pooling: how the held-out episodes make one inflation, per choice (True: the law,
            False: the constant): ``"episodes"``, the row-weighted mean of each episode's mean
            normalised squared error over the fitting folds' (`inflation_bound`); ``"pooled"``,
            the held-out episodes' summed squared error over the variance the fold fits
            predicted for them (`pooled_inflation_bound`). The two agree when the folds' fits
            agree; when one episode's errors dominate (a fit without it is far narrower), the
            mean of ratios is driven by that fold's small denominator, the pooled ratio is not.

    Returns:
        ``(gain, inflation)``: the held-out log-likelihood per row of the law minus that of the
        constant, and per choice the inflation of λ for episodes the fit has not seen. None
        with fewer than four episodes.
    """
    if np.unique(episode).size < CROSSFIT_MIN_EPISODES:
        return None
    fold = episode_folds(episode, folds)
    observed_rows = np.where(valid, ratio, 0.0)
    loglik = {True: 0.0, False: 0.0}
    ratios: dict[bool, list[float]] = {True: [], False: []}
    observed: dict[bool, list[float]] = {True: [], False: []}
    expected: dict[bool, list[float]] = {True: [], False: []}
    weights: list[int] = []
    for held in np.unique(fold):
        fit_rows = fold != held
        fit = fit_rows[:, None] & valid
        test = ~fit_rows[:, None] & valid
        for law, slope_bounds in ((True, bounds), (False, (0.0, 0.0))):
            (c, b), _ = fit_log_scale(feature[fit], ratio[fit], slope_bounds=slope_bounds)
            eta = c + b * feature
            loglik[law] += float(np.sum(-0.5 * (eta + ratio * np.exp(-eta))[test]))
            nees = np.where(valid, ratio * np.exp(-eta), 0.0)
            in_sample = nees[fit].sum() / fit.sum()
            predicted = np.where(valid, np.exp(eta) * in_sample, 0.0)
            for e in np.unique(episode[~fit_rows]):
                rows = episode == e
                n = valid[rows].sum()
                if n:
                    ratios[law].append(nees[rows].sum() / n / in_sample)
                    observed[law].append(float(observed_rows[rows].sum()))
                    expected[law].append(float(predicted[rows].sum()))
                    if law:         # one weight per held-out episode, shared by both choices
                        weights.append(int(n))
    gain = (loglik[True] - loglik[False]) / max(int(valid.sum()), 1)
    if pooling == "pooled":
        inflation = {law: float(pooled_inflation_bound(np.asarray(observed[law]),
                                                       np.asarray(expected[law])))
                     for law in ratios}
    else:
        inflation = {law: float(inflation_bound(np.asarray(r)[None],
                                                np.asarray(weights)[None])[0])
                     for law, r in ratios.items()}
    return gain, inflation


def fit_residual_scale(arrays: StackedArrays, params: np.ndarray, *, smooth: bool,
                       crossfit: bool = True, population: StartSpread | None = None,
                       lookahead: int | None = None, folds: int = CROSSFIT_FOLDS,
                       pooling: str = CROSSFIT_POOLING, member_spread: bool = True
                       ) -> tuple[ResidualScale, dict[str, Any]]:
    """The residual scale of one estimator kind at its fitted fusion parameters.

    Args:
        arrays: the calibration rows.
        params: (3, 5) per-axis ``(m, q, ρ, ρ_c, τ)`` (already inflated).
        smooth: the smoother's two-sided form instead of the causal one.
        crossfit: raise the intercept by the episode-wise cross-fit's inflation.
        population: the start poses of every labelled episode the set was made from; the
            intercept then also carries the calibration episodes' errors to the population's
            spread of starts (`hapticpose.estimation.start_spread`). None: no such factor.
        lookahead: the smoother's look-ahead in steps (`kalman_rows`), None: the whole row.
        folds: episode folds of the cross-fit (`episode_folds`).
        pooling: how the cross-fit pools its held-out episodes (`CROSSFIT_POOLINGS`).
        member_spread: offer the law Γ's members' spread (``arrays.spread``), per axis, kept
            where the cross-fit shows it helps (`_fit_spread`); offered only where every fold
            of the cross-fit holds two episodes or more (with fewer, a second regressor's
            held-out gain is the noise of a few episodes).

    Returns:
        ``(scale, report)``; report holds per axis the chosen τ, the log-likelihood per step
        without and with the scale, the cross-fit inflation and the start-spread factor.
    """
    if pooling not in CROSSFIT_POOLINGS:
        raise ValueError(f"fit_residual_scale: pooling must be one of "
                         f"{', '.join(CROSSFIT_POOLINGS)}, got {pooling!r}")
    mean, var, _, _ = kalman_rows(arrays, params[None], smooth=smooth, lookahead=lookahead)
    mean, var = mean[0], var[0]
    err = truth_error(arrays, mean)
    ratio = err ** 2 / var
    m = params[arrays.axis, 0]
    feats = {tau: _features(arrays, mean, m, tau, smooth) for tau in TAU_GRID_S}
    offer_member = member_spread and arrays.spread is not None \
        and bool(np.isfinite(arrays.spread).any()) \
        and np.unique(arrays.episode).size >= 2 * int(folds)   # every fold two episodes or more
    ref_mm = float(np.nanmedian(arrays.spread)) if offer_member else 1.0
    ref_mm = ref_mm if np.isfinite(ref_mm) and ref_mm > 0 else 1.0
    member_feats = {tau: _spread_features(arrays, tau, smooth, ref_mm) for tau in TAU_GRID_S} \
        if offer_member else None
    member_slopes, member_taus, member_reports = [0.0] * 3, [1.0] * 3, []
    taus, coefs, before, after, inflation, gains, spread = [], [], [], [], [], [], []
    for axis in range(3):
        rows = arrays.axis == axis
        ok = arrays.valid[rows]
        r_ax = ratio[rows][ok]
        logvar = np.log(var[rows][ok])
        tau, w = best_time_constant({t: f[rows][ok] for t, f in feats.items()}, r_ax)
        f_ax = feats[tau][rows]
        # the residual law only where it predicts episodes it was not fitted on better than a
        # constant scale does (few or unlike episodes: a constant)
        cross = _cross_fit(arrays.episode[rows], ok, f_ax, ratio[rows], folds, pooling)
        keep = cross is not None and cross[0] > 0.0
        if not keep:
            w, _ = fit_log_scale(f_ax[ok], r_ax, slope_bounds=(0.0, 0.0))
        gains.append(0.0 if cross is None else cross[0])  # 0: too few episodes to tell
        k = cross[1][keep] if crossfit and cross is not None else 1.0
        member_eta = np.zeros_like(f_ax)
        if member_feats is not None:
            fitted = _fit_spread(arrays.episode[rows], ok, ratio[rows] * np.exp(-w[1] * f_ax),
                                 {tau: f[rows] for tau, f in member_feats.items()}, folds,
                                 pooling)
            member_reports.append(fitted[-1])
            if fitted[0] is not None:
                member_taus[axis], (c_member, member_slopes[axis]), k_member = fitted[:3]
                w = np.array([c_member, w[1]])
                k = k_member if crossfit else 1.0
                member_eta = member_slopes[axis] * member_feats[member_taus[axis]][rows]
        w = w + np.array([np.log(k), 0.0])
        if population is not None:
            with np.errstate(invalid="ignore", divide="ignore"):   # padding steps
                normalised = err[rows] / np.sqrt(var[rows]
                                                 * np.exp(w[0] + w[1] * f_ax + member_eta))
            factor, spread_report = spread_factor(normalised, ok, arrays.truth[rows, 0], axis,
                                                  population)
            w = w + np.array([np.log(factor), 0.0])
            spread.append(spread_report)
        eta = w[0] + w[1] * f_ax[ok] + member_eta[ok]
        before.append(float(np.mean(-0.5 * (r_ax + logvar + np.log(2 * np.pi)))))
        after.append(float(np.mean(-0.5 * (r_ax * np.exp(-eta) + eta + logvar
                                           + np.log(2 * np.pi)))))
        taus.append(tau)
        coefs.append(w)
        inflation.append(k)
    scale = ResidualScale(tau_s=tuple(taus), intercept=tuple(float(c[0]) for c in coefs),
                          slope=tuple(float(c[1]) for c in coefs),
                          spread_slope=tuple(float(v) for v in member_slopes),
                          spread_tau_s=tuple(float(v) for v in member_taus),
                          spread_ref_mm=ref_mm)
    report = {"tau_s": taus, "loglik_per_step_unscaled": before,
              "loglik_per_step_scaled": after, "crossfit_inflation": inflation,
              "held_out_gain_per_step": gains, "crossfit_folds": int(folds),
              "crossfit_pooling": pooling,
              "member_spread": None if member_feats is None else
              {"ref_mm": ref_mm, "axes": member_reports}}
    if population is not None:
        report["start_spread"] = spread
    return scale, report


def _fit_spread(episode: np.ndarray, ok: np.ndarray, ratio: np.ndarray,
                features: dict[float, np.ndarray], folds: int, pooling: str
                ) -> tuple[Any, ...]:
    """The members' spread term of one axis, on top of its residual law.

    ``ratio`` is e²/var already divided by the residual law's factor (its slope fixed), so the
    term is a second Gamma regression like the first: per τ, ``(c, b^s)`` maximise the
    log-likelihood with b^s in `SPREAD_SLOPE_BOUNDS`, the best τ is kept, and the term is kept
    only if, fitted with each fold of the episodes left out in turn, it predicts the left-out
    episodes better than the residual law alone.

    Returns:
        ``(τ, (c, b^s), inflation, report)`` when kept, else ``(None, None, None, report)``;
        the report has the τ, slope and held-out gain per step.
    """
    tau, coef = best_time_constant({t: f[ok] for t, f in features.items()}, ratio[ok],
                                   SPREAD_SLOPE_BOUNDS)
    cross = _cross_fit(episode, ok, features[tau], ratio, folds, pooling,
                       bounds=SPREAD_SLOPE_BOUNDS) if coef[1] > 0.0 else None
    gain = 0.0 if cross is None else cross[0]
    report = {"tau_s": float(tau), "slope": float(coef[1]), "held_out_gain_per_step": gain,
              "kept": bool(cross is not None and gain > 0.0)}
    if not report["kept"]:
        return None, None, None, report
    return tau, (float(coef[0]), float(coef[1])), cross[1][True], report


def inflation_bound(ratios: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(A,) upper one-standard-error bound of the weighted mean of held-out ratios, ≥ 1.

    Args:
        ratios: (A, n) held-out / in-sample normalised squared error, per episode.
        weights: (A, n) rows per episode.
    """
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum(axis=1, keepdims=True)
    mean = (w * ratios).sum(axis=1)
    n_eff = 1.0 / (w ** 2).sum(axis=1)
    se = np.sqrt((w * (ratios - mean[:, None]) ** 2).sum(axis=1) / np.maximum(n_eff - 1.0, 1.0))
    return np.maximum(1.0, mean + se)


def pooled_inflation_bound(observed: np.ndarray, expected: np.ndarray) -> float:
    """Upper one-standard-error bound of Σ observed / Σ expected over episodes, ≥ 1.

    The standard error is the ratio estimator's, linearised with the episodes as the units:
    se² = Σ (o − R e)² / (Σ e)² · n / (n − 1).

    Args:
        observed: (n,) each held-out episode's summed e² / var.
        expected: (n,) what the fit without it predicted for the same rows.
    """
    o = np.asarray(observed, dtype=np.float64)
    e = np.asarray(expected, dtype=np.float64)
    if o.shape != e.shape or o.ndim != 1 or o.size < 2 or not np.all(e > 0):
        raise ValueError(f"pooled_inflation_bound: (n,) observed and positive expected with "
                         f"n >= 2, got {o.shape} and {e.shape}")
    total = e.sum()
    ratio = o.sum() / total
    se = np.sqrt(np.sum((o - ratio * e) ** 2) / total ** 2 * o.size / (o.size - 1))
    return max(1.0, float(ratio + se))


__all__ = ["CROSSFIT_FOLDS", "CROSSFIT_POOLING", "CROSSFIT_POOLINGS", "SLOPE_BOUNDS",
           "TAU_GRID_S", "best_time_constant", "episode_folds", "fit_log_scale",
           "fit_residual_scale", "inflation_bound", "pooled_inflation_bound"]
