"""Fit the residual scale (`hapticpose.estimation.residual_scale`) with the rest of the calibration.

At the fitted fusion parameters, the surrogate's estimate of every stacked row gives the
normalised residuals ε² of the measurements and the error of the estimate. Per axis and per
candidate time constant τ, ``(c, b)`` of log λ = c + b · log((1 + S)/(1 + W)) maximise the
log-likelihood of the true pose under N(estimate, λ · var) — a convex problem (a Gamma
regression of e²/var on the feature), solved by Newton's method. The τ of the highest
log-likelihood is kept. An episode-wise cross-fit then raises c by how much the fit understates
the error of episodes it has not seen, as `crossfit_inflation` does for the noise variances.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hapticpose.data.episode import wrap_angle
from hapticpose.estimation.calibration_surrogate import StackedArrays, kalman_rows
from hapticpose.estimation.residual_scale import ResidualScale, discounted_sums

#: candidate time constants of the residuals' discounting, seconds
TAU_GRID_S = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
#: ridge on the slope b (keeps the Newton steps finite when the feature barely varies)
_RIDGE = 1e-3


def _features(arrays: StackedArrays, mean: np.ndarray, m: np.ndarray, tau_s: float,
              smooth: bool) -> np.ndarray:
    """(R, T) log((1 + S)/(1 + W)) of every stacked row at one τ."""
    diff = arrays.z - mean
    theta = arrays.axis == 2
    diff[theta] = wrap_angle(diff[theta])
    eps = np.where(arrays.valid, diff ** 2 / (m[:, None] * arrays.r), np.nan)
    decay = np.exp(-arrays.dt / tau_s)
    S, W = discounted_sums(eps.T, decay.T, two_sided=smooth)
    return (np.log1p(S) - np.log1p(W)).T


def fit_log_scale(feature: np.ndarray, ratio: np.ndarray, iterations: int = 40
                  ) -> tuple[np.ndarray, float]:
    """``(c, b)`` maximising Σ −½ (c + b f + ratio e^{−c − b f}) and that maximum per row.

    Args:
        feature: (n,) f per row.
        ratio: (n,) e² / var per row.
        iterations: Newton steps.
    """
    X = np.stack([np.ones_like(feature), feature], axis=1)
    w = np.array([np.log(max(float(np.mean(ratio)), 1e-12)), 0.0])
    ridge = np.diag([0.0, _RIDGE]) * len(feature)

    def nll(w: np.ndarray) -> float:
        eta = X @ w
        return float(0.5 * np.sum(eta + ratio * np.exp(-eta)) + 0.5 * w @ ridge @ w)

    current = nll(w)
    for _ in range(iterations):
        s = ratio * np.exp(-(X @ w))
        grad = 0.5 * X.T @ (1.0 - s) + ridge @ w
        hess = 0.5 * (X * s[:, None]).T @ X + ridge
        step = np.linalg.solve(hess + 1e-9 * np.eye(2), grad)
        t = 1.0
        while t > 1e-4:  # backtracking: the objective is convex, so a shorter step improves it
            trial = w - t * step
            value = nll(trial)
            if value <= current:
                break
            t *= 0.5
        else:
            break
        if current - value < 1e-10 * max(1.0, abs(current)):
            w, current = trial, value
            break
        w, current = trial, value
    return w, -current / len(feature)


def fit_residual_scale(arrays: StackedArrays, params: np.ndarray, *, smooth: bool,
                       crossfit: bool = True) -> tuple[ResidualScale, dict[str, Any]]:
    """The residual scale of one estimator kind at its fitted fusion parameters.

    Args:
        arrays: the calibration rows.
        params: (3, 5) per-axis ``(m, q, ρ, ρ_c, τ)`` (already inflated).
        smooth: the smoother's two-sided form instead of the causal one.
        crossfit: raise the intercept by the episode-wise cross-fit's inflation.

    Returns:
        ``(scale, report)``; report holds per axis the chosen τ, the log-likelihood per step
        without and with the scale, and the cross-fit inflation.
    """
    mean, var, _, _ = kalman_rows(arrays, params[None], smooth=smooth)
    mean, var = mean[0], var[0]
    err = mean - arrays.truth
    theta = arrays.axis == 2
    err[theta] = wrap_angle(err[theta])
    ratio = err ** 2 / var
    m = params[arrays.axis, 0]
    feats = {tau: _features(arrays, mean, m, tau, smooth) for tau in TAU_GRID_S}
    taus, coefs, before, after, inflation = [], [], [], [], []
    for axis in range(3):
        rows = arrays.axis == axis
        ok = arrays.valid[rows]
        r_ax = ratio[rows][ok]
        logvar = np.log(var[rows][ok])
        best = None
        for tau, f in feats.items():
            w, ll = fit_log_scale(f[rows][ok], r_ax)
            if best is None or ll > best[2]:
                best = (tau, w, ll)
        tau, w, _ = best
        f_ax = feats[tau][rows]
        if crossfit:
            k = _crossfit_factor(arrays.episode[rows], ok, f_ax, ratio[rows])
            w = w + np.array([np.log(k), 0.0])
        else:
            k = 1.0
        eta = w[0] + w[1] * f_ax[ok]
        before.append(float(np.mean(-0.5 * (r_ax + logvar + np.log(2 * np.pi)))))
        after.append(float(np.mean(-0.5 * (r_ax * np.exp(-eta) + eta + logvar
                                           + np.log(2 * np.pi)))))
        taus.append(tau)
        coefs.append(w)
        inflation.append(k)
    scale = ResidualScale(tau_s=tuple(taus), intercept=tuple(float(c[0]) for c in coefs),
                          slope=tuple(float(c[1]) for c in coefs))
    report = {"tau_s": taus, "loglik_per_step_unscaled": before,
              "loglik_per_step_scaled": after, "crossfit_inflation": inflation}
    return scale, report


def _crossfit_factor(episode: np.ndarray, valid: np.ndarray, feature: np.ndarray,
                     ratio: np.ndarray) -> float:
    """Inflation of λ for episodes the fit has not seen (one axis).

    The episodes are split by parity; each half's fit scores the other half. Each held-out
    episode gives the ratio of its mean normalised squared error to the fitting half's; the
    inflation is the upper one-standard-error bound of their row-weighted mean, never below 1.

    Args:
        episode: (R,) episode of each stacked row of this axis.
        valid: (R, T) real steps.
        feature: (R, T) the residual feature at the chosen τ.
        ratio: (R, T) e² / var.
    """
    eps_ids = np.unique(episode)
    if eps_ids.size < 4:
        return 1.0
    ratios, weights = [], []
    for parity in (0, 1):
        fit_rows = episode % 2 == parity
        w, _ = fit_log_scale(feature[fit_rows][valid[fit_rows]], ratio[fit_rows][valid[fit_rows]])
        nees = np.where(valid, ratio * np.exp(-(w[0] + w[1] * feature)), 0.0)
        in_sample = nees[fit_rows].sum() / valid[fit_rows].sum()
        for e in np.unique(episode[~fit_rows]):
            rows = episode == e
            n = valid[rows].sum()
            if n:
                ratios.append(nees[rows].sum() / n / in_sample)
                weights.append(n)
    return float(inflation_bound(np.asarray(ratios)[None], np.asarray(weights)[None])[0])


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


__all__ = ["TAU_GRID_S", "fit_log_scale", "fit_residual_scale", "inflation_bound"]
