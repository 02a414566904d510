"""Fit the estimators' fusion parameters on a model set's own labelled episodes.

Every estimator fuses the same linear-Gaussian model per axis a ∈ (x, y, θ):

    z_t = s_t + d_t + v_t,              v_t ~ N(0, (1 − ρ − ρ_c) m r_t)       (white part)
    s_{t+1} = s_t + δ_t + w_t,          w_t ~ N(0, q Q_t)                       (motion prior)
    d_{t+1} = φ_t d_t + (1 − φ_t) κ + u_t,  u_t ~ N(0, ρ m r_{t+1} (1 − φ_t²)), φ_t = e^{−Δt/τ}
    κ ~ N(0, ρ_c m r_0),  d_0 − κ ~ N(0, ρ m r_0)                                (bias process)

with r_t the critic's variance and Q_t the motion prior's, both evaluated once per episode. The
five parameters per axis θ_a = (m, q, ρ, ρ_c, τ) are chosen to maximise the log-likelihood of
the true pose under the estimate (θ error wrapped) on labelled episodes the networks were not
fitted on — the smoother's marginals (RTS) for ``smoother``, the filter's (Kalman) for the
causal estimators. (Optionally the measurements' own innovation log-likelihood is added.) An
episode-wise cross-fit then measures how much that fit understates the error of unseen
episodes and inflates the noise variances by it (`crossfit_inflation`). With a diagonal critic
and the motion covariance's diagonal the axes decouple, so each axis is searched on its own, and
the exact Kalman/RTS recursions run for many candidate parameters and episodes at once (numpy,
batched: `hapticpose.estimation.calibration_surrogate`), the surrogate of the full estimator
passes.

The particle filter's Student-t likelihood tail ν is fitted by maximum likelihood on the filter's
normalised innovations at the fitted parameters.

Last, each kind's residual scale (`hapticpose.estimation.residual_scale`) is fitted at those
parameters by the same criterion (`hapticpose.estimation.calibration_scale`): the covariance of
the estimate grows where the measurements sit far from it, as the linear-Gaussian model alone
cannot say.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.estimation.calibration_scale import (
    CROSSFIT_FOLDS,
    CROSSFIT_MIN_EPISODES,
    CROSSFIT_POOLING,
    CROSSFIT_POOLINGS,
    episode_folds,
    fit_residual_scale,
    inflation_bound,
)
from hapticpose.estimation.calibration_surrogate import (
    CalibrationError,
    StackedArrays,
    axis_episode_log_likelihood,
    axis_nees,
    axis_sums,
    episode_log_likelihood,
    episode_nees,
    episode_steps,
    kalman_rows,
    row_log_likelihood,
    stacked_arrays,
    with_start_priors,
)
from hapticpose.estimation.fusion import FusionConfig
from hapticpose.estimation.start_prior import (
    StartPriorError,
    cross_fitted_priors,
    fit_start_prior,
)
from hapticpose.estimation.start_spread import StartSpread
from hapticpose.estimation.theta_hypotheses import (
    ThetaHypotheses,
    hypotheses_of_stacked,
    hypothesis_corrected,
)
from hapticpose.factors.error_process import BiasProcess

#: Fewest labelled episodes `recalibrate` fits on; below `CROSSFIT_MIN_EPISODES` the
#: variances are not inflated by the cross-fit, and the command says so.
MIN_RECALIBRATION_EPISODES = 2
#: Calibration file layout version (inside the model set's ``calibration.json``).
CALIBRATION_VERSION = 1
#: A model set's roles whose labelled episodes make the population of grasps a calibration is
#: carried to (`hapticpose.estimation.start_spread`); the test role's labels are never read.
POPULATION_ROLES = ("train", "critic", "validation")
#: Estimators whose output at t uses rows ≤ t: they share the filter's calibration.
CAUSAL_ESTIMATORS = ("pf", "fixed-lag", "ukf")
#: Search box per parameter, in the search's coordinates (log for scales and τ).
_BOUNDS = {
    "log_m": (np.log(0.05), np.log(50.0)),
    "log_q": (np.log(0.05), np.log(400.0)),
    "rho": (0.02, 0.97),
    "rho_c_share": (0.01, 0.95),      # ρ_c as a share of what ρ leaves: ρ_c = share (1 − ρ)
    "log_tau": (np.log(0.3), np.log(300.0)),
}
_NAMES = tuple(_BOUNDS)
#: start of the search per axis (x, y, θ): (m, q, ρ, ρ_c, τ_s)
_START = np.array([[3.0, 6.0, 0.9, 0.05, 10.0], [3.0, 6.0, 0.9, 0.05, 10.0],
                   [3.0, 2.0, 0.9, 0.05, 6.0]])


@dataclass(frozen=True)
class CalibrationConfig:
    """How the calibration is searched.

    Attributes:
        population: candidates per cross-entropy iteration (evaluated in one batched pass).
        elite: candidates kept to refit the search distribution.
        iterations: cross-entropy iterations per estimator kind (all axes side by side).
        refit_iterations: iterations of each half's refit in the cross-fitted consistency
            check (0 disables it).
        innovation_weight: weight of the measurements' innovation log-likelihood added to the
            criterion (0: the estimate's log-likelihood of the truth alone). It steadies fits on
            very few episodes of a well-specified model; on the published data, whose odometry
            error is correlated over steps, it pulls toward the generative fit and costs accuracy.
        residual_scale: also fit each kind's residual scale
            (`hapticpose.estimation.calibration_scale`); False leaves the covariance as the
            linear-Gaussian model gives it.
        seed: seed of the search (same seed, same calibration).
        max_rows: cap on the rows used (whole episodes, in content-hash order).
        lookahead: also choose the smoother's look-ahead (`choose_lookahead`); False keeps
            the whole episode.
        crossfit_folds: episode folds of the residual scale's cross-fit
            (`hapticpose.estimation.calibration_scale.episode_folds`; 2: two halves).
        crossfit_pooling: how that cross-fit pools its held-out episodes into one inflation
            (`hapticpose.estimation.calibration_scale.CROSSFIT_POOLINGS`).
        theta_floor: also try the measurements' θ variance floored at Γ's own θ spread
            (`hapticpose.estimation.models.ModelSet.measure_with`), kept where it fits the
            episodes better (`choose_theta_floor`); False: the critic's alone.
        member_spread: also offer the residual scale Γ's members' disagreement
            (`hapticpose.estimation.residual_scale`), kept per axis where the episode-wise
            cross-fit shows it helps; False: the residuals alone.
        start_prior: fit the start prior (`hapticpose.estimation.start_prior`) on the
            population's labelled episodes and start the rows without the glance from it;
            False: from a diffuse first pose, as sets without one do.
    """

    population: int = 32
    elite: int = 6
    iterations: int = 10
    refit_iterations: int = 4
    innovation_weight: float = 0.0
    residual_scale: bool = True
    seed: int = 0
    max_rows: int = 12000
    lookahead: bool = True
    crossfit_folds: int = CROSSFIT_FOLDS
    crossfit_pooling: str = CROSSFIT_POOLING
    theta_floor: bool = True
    member_spread: bool = True
    start_prior: bool = True

    def __post_init__(self) -> None:
        if self.population < 4 or not 2 <= self.elite < self.population:
            raise CalibrationError("CalibrationConfig: need population >= 4 and "
                                   "2 <= elite < population")
        if self.iterations < 1 or self.max_rows < 10:
            raise CalibrationError("CalibrationConfig: iterations >= 1 and max_rows >= 10")
        if isinstance(self.crossfit_folds, bool) or not isinstance(self.crossfit_folds, int) \
                or self.crossfit_folds < 2:
            raise CalibrationError("CalibrationConfig: crossfit_folds must be an integer >= 2, "
                                   f"got {self.crossfit_folds!r}")
        if self.crossfit_pooling not in CROSSFIT_POOLINGS:
            raise CalibrationError(f"CalibrationConfig: crossfit_pooling must be one of "
                                   f"{', '.join(CROSSFIT_POOLINGS)}, got "
                                   f"{self.crossfit_pooling!r}")


def crossfit_inflation(arrays: StackedArrays, params: np.ndarray, *, smooth: bool,
                       cfg: CalibrationConfig, rng: np.random.Generator) -> np.ndarray:
    """(3,) per-axis variance inflation for consistency on episodes the fit has not seen.

    The episodes are split in two halves; each half's parameters (refit from ``params``) score
    the other half's episodes. Each held-out episode gives the ratio of its normalised squared
    error to the fitting half's; the inflation is the upper one-standard-error bound of their
    row-weighted mean — how much a calibration fitted on a finite set of episodes may
    understate the error of new ones, given how much episodes differ. It is applied to every
    noise variance (which scales the posterior covariance by the same factor). Never below 1.
    """
    n_ep = int(arrays.episode.max()) + 1
    if cfg.refit_iterations <= 0 or n_ep < CROSSFIT_MIN_EPISODES:
        return np.ones(3)
    half = episode_folds(arrays.episode, 2)
    halves = [half == 0, half == 1]
    ratios, weights = [], []
    for fit_rows, test_rows in (halves, halves[::-1]):
        part = arrays.subset(fit_rows)
        p_half, _ = search(part, smooth=smooth, start=params, cfg=cfg, rng=rng,
                           iterations=cfg.refit_iterations, spread=1.0 / 16.0)
        in_sample = axis_nees(part, p_half, smooth)
        held = episode_nees(arrays, p_half, smooth)                  # (3, E)
        steps = episode_steps(arrays)
        cols = np.unique(arrays.episode[test_rows])
        ratios.append(held[:, cols] / in_sample[:, None])
        weights.append(steps[:, cols])
    return inflation_bound(np.concatenate(ratios, axis=1), np.concatenate(weights, axis=1))


def _decode(u: np.ndarray) -> np.ndarray:
    """(..., 5) search coordinates → (..., 5) parameters (m, q, ρ, ρ_c, τ)."""
    rho = u[..., 2]
    return np.stack([np.exp(u[..., 0]), np.exp(u[..., 1]), rho, u[..., 3] * (1.0 - rho),
                     np.exp(u[..., 4])], axis=-1)


def _encode(p: np.ndarray) -> np.ndarray:
    rho = p[..., 2]
    return np.stack([np.log(p[..., 0]), np.log(p[..., 1]), rho, p[..., 3] / (1.0 - rho),
                     np.log(p[..., 4])], axis=-1)


def search(arrays: StackedArrays, *, smooth: bool, start: np.ndarray, cfg: CalibrationConfig,
           rng: np.random.Generator, iterations: int | None = None, spread: float = 0.25
           ) -> tuple[np.ndarray, np.ndarray]:
    """Cross-entropy search of the per-axis parameters.

    The axes are independent problems, searched side by side in one batched pass per iteration.

    Args:
        arrays: the stacked rows (all axes and glance modes).
        smooth: fit the smoother's marginals (else the filter's).
        start: (3, 5) initial parameters.
        cfg: search settings.
        rng: the search's randomness.
        iterations: override of ``cfg.iterations`` (a refit).
        spread: initial standard deviation of the search, as a share of each bound's width.

    Returns:
        ``(params (3, 5), log-likelihood per valid step (3,))``.
    """
    lo = np.array([_BOUNDS[n][0] for n in _NAMES])
    hi = np.array([_BOUNDS[n][1] for n in _NAMES])
    mu = np.clip(_encode(start), lo, hi)                       # (3, 5)
    sd = np.broadcast_to((hi - lo) * spread, (3, 5)).copy()
    steps = np.array([arrays.valid[arrays.axis == a].sum() for a in range(3)])

    def objective(u: np.ndarray) -> np.ndarray:                # (P, 3, 5) → (P, 3)
        mean, var, _, innovation_ll = kalman_rows(arrays, _decode(u), smooth=smooth)
        f = row_log_likelihood(arrays, mean, var)
        if cfg.innovation_weight:
            f = f + cfg.innovation_weight * axis_sums(arrays, innovation_ll)
        return np.where(np.isfinite(f), f, -np.inf)

    best_u = mu.copy()
    best_f = objective(mu[None])[0]
    for _ in range(cfg.iterations if iterations is None else iterations):
        u = np.clip(mu[None] + sd[None] * rng.standard_normal((cfg.population - 1, 3, 5)),
                    lo, hi)
        u = np.concatenate([best_u[None], u])
        f = objective(u)
        order = np.argsort(-f, axis=0)                         # (P, 3)
        for a in range(3):
            if f[order[0, a], a] > best_f[a]:
                best_u[a], best_f[a] = u[order[0, a], a], f[order[0, a], a]
            elite = u[order[:cfg.elite, a], a]
            mu[a] = elite.mean(axis=0)
            sd[a] = np.maximum(elite.std(axis=0), (hi - lo) * 1e-3)
    return _decode(best_u), best_f / np.maximum(steps, 1)


def student_nu_mle(nis: np.ndarray) -> float | None:
    """ML Student-t degrees of freedom of normalised innovations (None: Gaussian is best).

    The particle filter's likelihood is a Student-t with the innovation covariance S as its
    *scale*, so the fit is in that form: x = y/√S ~ t_ν(0, 1).

    Args:
        nis: (n,) squared normalised innovations y²/S (one axis each).
    """
    from scipy.special import gammaln

    nis = np.asarray(nis, dtype=np.float64)
    nis = nis[np.isfinite(nis)]
    if nis.size < 20:
        return None
    grid = np.array([2.0, 3.0, 4.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0])

    def ll(nu: float) -> float:
        return float(np.sum(gammaln((nu + 1) / 2) - gammaln(nu / 2) - 0.5 * np.log(nu * np.pi)
                            - (nu + 1) / 2 * np.log1p(nis / nu)))

    gauss = float(np.sum(-0.5 * (nis + np.log(2 * np.pi))))
    scores = [ll(nu) for nu in grid]
    k = int(np.argmax(scores))
    return None if gauss >= scores[k] else float(grid[k])


def _fusion_from_params(params: np.ndarray, base: FusionConfig) -> FusionConfig:
    """(3, 5) per-axis parameters → a FusionConfig."""
    m, q, rho, rho_c, tau = (tuple(float(v) for v in params[:, i]) for i in range(5))
    bias = BiasProcess(fraction=rho, constant_fraction=rho_c, tau_s=tau,
                       max_gap_factor=base.bias.max_gap_factor)
    return replace(base, bias=bias, motion_scale=q, measurement_scale=m)


#: Look-ahead horizons (steps) the smoother's calibration compares with the whole episode.
LOOKAHEAD_STEPS = (5, 10, 20, 40, 80, 160)
#: Fewest calibration episodes whose spread of gains can judge a look-ahead.
LOOKAHEAD_MIN_EPISODES = 4


def choose_lookahead(arrays: StackedArrays, params: np.ndarray,
                     candidates: Sequence[int] = LOOKAHEAD_STEPS
                     ) -> tuple[int | None, dict[str, Any]]:
    """The smoother's look-ahead (steps), or None for the whole episode.

    Each candidate's log-likelihood of the truth (`episode_log_likelihood`, per-axis scale
    profiled out) is compared with the whole episode's, episode by episode. The best of them,
    the whole episode included, has the largest summed gain. The one-standard-error rule then
    keeps the shortest horizon whose sum is within one standard error (from the episodes'
    spread of paired differences) of the best's: a longer look-ahead trusts the model over a
    longer stretch, where it is wrong (`benchmarks/smoother_horizon.py`), so it must be more
    than noise better to be kept.

    Args:
        arrays: the calibration rows.
        params: (3, 5) the smoother's fitted parameters.
        candidates: horizons to try, in steps (those not shorter than the longest row are
            the whole episode and skipped).

    Returns:
        ``(steps or None, report)``; the report has each candidate's gain per step over the
        whole episode with its standard error, and how far it is behind the best with that
        difference's standard error.
    """
    steps_total = max(int(arrays.valid.sum()), 1)
    n_ep = int(arrays.episode.max()) + 1
    rule = ("the shortest horizon whose log-likelihood (per-axis scale profiled out) is within "
            "one standard error of the best candidate's, the whole episode included")
    if n_ep < LOOKAHEAD_MIN_EPISODES:
        return None, {"steps": None, "candidates": {}, "rule": rule,
                      "skipped": f"{n_ep} episodes (fewer than {LOOKAHEAD_MIN_EPISODES})"}
    mean, var, _, _ = kalman_rows(arrays, params[None], smooth=True)
    whole = episode_log_likelihood(arrays, mean[0], var[0])
    longest = int(arrays.valid.sum(axis=1).max())
    gains: dict[int | None, np.ndarray] = {}
    for L in sorted(int(c) for c in candidates):
        if L >= longest:
            continue
        mean, var, _, _ = kalman_rows(arrays, params[None], smooth=True, lookahead=L)
        gain = episode_log_likelihood(arrays, mean[0], var[0]) - whole          # (E,)
        if np.isfinite(gain).all():     # a horizon that cannot be scored is not kept
            gains[L] = gain
    gains[None] = np.zeros_like(whole)
    steps, best_key = shortest_within_one_se(gains)
    best = gains[best_key]
    tried = {str(L): {"gain_per_step": float(gain.sum()) / steps_total,
                      "se_per_step": _se_of_sum(gain) / steps_total,
                      "behind_best_per_step": float((best - gain).sum()) / steps_total,
                      "se_behind_best_per_step": _se_of_sum(best - gain) / steps_total}
             for L, gain in gains.items() if L is not None}
    return steps, {"steps": steps, "best": best_key, "candidates": tried, "rule": rule}


def _se_of_sum(per_episode: np.ndarray) -> float:
    """Standard error of the sum of independent per-episode values (from their spread)."""
    return float(np.std(per_episode, ddof=1) * np.sqrt(per_episode.size))


def shortest_within_one_se(gains: dict[Any, np.ndarray]) -> tuple[Any, Any]:
    """The one-standard-error rule over candidates ordered from the most conservative.

    Args:
        gains: candidate → (E,) per-episode score (higher is better), in order of preference
            (the first is the most conservative); at least 2 episodes each.

    Returns:
        ``(chosen, best)``: ``best`` has the largest summed score; ``chosen`` is the first
        candidate whose sum is within one standard error of the paired per-episode
        differences of the best's.
    """
    best = max(gains, key=lambda k: float(gains[k].sum()))
    # the best is within one standard error of itself (0 behind it, 0 error): the search ends
    chosen = next(k for k, g in gains.items()
                  if float((gains[best] - g).sum()) <= _se_of_sum(gains[best] - g))
    return chosen, best


def _causal_axis_scores(arrays: StackedArrays, cfg: CalibrationConfig,
                        rng: np.random.Generator) -> list[np.ndarray]:
    """Per axis, the (E,) episode log-likelihood of the truth under the causal filter.

    The filter runs at the causal parameters searched on ``arrays``: how a calibration variant
    (the θ floor, the start prior) is judged against the plain rows.
    """
    params, _ = search(arrays, smooth=False, start=_START, cfg=cfg, rng=rng)
    mean, var, _, _ = kalman_rows(arrays, params[None], smooth=False)
    return [axis_episode_log_likelihood(arrays, mean[0], var[0], a) for a in range(3)]


def choose_theta_floor(plain: StackedArrays, floored: StackedArrays, cfg: CalibrationConfig,
                       rng: np.random.Generator) -> tuple[bool, dict[str, Any]]:
    """Whether the θ variance floored at Γ's own spread fits the calibration episodes better.

    Each variant's causal parameters are searched on its own rows; the θ rows' log-likelihood
    of the truth under the causal filter at them is compared episode by episode, and the
    one-standard-error rule (`shortest_within_one_se`) keeps the critic's variance alone unless
    the floor is better by more than one standard error of the paired differences. The floor
    is no fitted parameter, so the two are compared on the episodes both were searched on.

    Returns:
        ``(floor, report)``; the report has the gain per θ step and its standard error.
    """
    scores = {name: _causal_axis_scores(arrays, cfg, rng)[2]
              for name, arrays in (("critic", plain), ("floor", floored))}
    chosen, best = shortest_within_one_se(scores)
    steps = max(int(plain.valid[plain.axis == 2].sum()), 1)
    gain = scores["floor"] - scores["critic"]
    return chosen == "floor", {
        "theta_floor": chosen == "floor", "best": best,
        "rule": "the critic's θ variance unless the floor at Γ's own θ spread is better by more "
                "than one standard error (θ log-likelihood of the truth, causal filter)",
        "gain_per_theta_step": float(gain.sum()) / steps,
        "se_per_theta_step": _se_of_sum(gain) / steps if gain.size > 1 else None}


def choose_start_prior_axes(plain: StackedArrays, primed: StackedArrays, cfg: CalibrationConfig,
                            rng: np.random.Generator) -> tuple[list[bool], list[dict[str, Any]]]:
    """Per axis, whether the fused estimate is better with the start prior than without it.

    The causal parameters are searched on each variant's rows (diffuse first poses; the start
    prior on every row without the glance); per axis, the log-likelihood of the truth under the
    causal filter at them is compared episode by episode over every row of both glance modes,
    and the one-standard-error rule (`shortest_within_one_se`) keeps the diffuse start unless
    the prior is better by more than one standard error of the paired differences. The start
    pose's own cross-validation (`fit_start_prior`) cannot see this: a prior can be right about
    the start and still pull a filter off (a θ spread no Gaussian describes).

    Returns:
        ``(axes (3,), report)``; the report has, per axis, the gain per step and its error.
    """
    scores = {name: _causal_axis_scores(arrays, cfg, rng)
              for name, arrays in (("diffuse", plain), ("prior", primed))}
    steps = episode_steps(plain).sum(axis=1)
    axes, report = [], []
    for a in range(3):
        pair = {"diffuse": scores["diffuse"][a], "prior": scores["prior"][a]}
        chosen, _ = shortest_within_one_se(pair)
        gain = pair["prior"] - pair["diffuse"]
        axes.append(chosen == "prior")
        report.append({"kept": chosen == "prior",
                       "gain_per_step": float(gain.sum()) / max(int(steps[a]), 1),
                       "se_per_step": _se_of_sum(gain) / max(int(steps[a]), 1)})
    return axes, report


def _fit_kind(arrays: StackedArrays, smooth: bool, glance_modes: Sequence[bool],
              base: FusionConfig, cfg: CalibrationConfig, rng: np.random.Generator,
              population: StartSpread | None = None
              ) -> tuple[FusionConfig, np.ndarray, dict[str, Any]]:
    """Search, cross-fit inflation and residual scale of one estimator kind.

    Returns:
        ``(fusion, params (3, 5), validation report)``.
    """
    params, ll = search(arrays, smooth=smooth, start=_START, cfg=cfg, rng=rng)
    inflation = crossfit_inflation(arrays, params, smooth=smooth, cfg=cfg, rng=rng)
    params[:, :2] *= inflation[:, None]
    fusion = _fusion_from_params(params, base)
    report = {"loglik_per_step": float(ll.sum()),
              "loglik_per_step_axes": [float(v) for v in ll],
              "crossfit_inflation": [float(v) for v in inflation],
              "nees_per_axis": axis_nees(arrays, params, smooth).tolist()}
    lookahead = None
    if smooth and cfg.lookahead:
        lookahead, report["lookahead"] = choose_lookahead(arrays, params)
        if lookahead is not None:
            step_s = float(np.median(arrays.dt[arrays.dt > 0])) if (arrays.dt > 0).any() \
                else base.default_dt_s
            fusion = replace(fusion, lookahead_s=lookahead * step_s)
            report["lookahead"]["seconds"] = fusion.lookahead_s
    if cfg.residual_scale:
        # one law per glance mode: with the glance the episode's offset is known
        scales = {}
        for mode in glance_modes:
            scales[mode], scale_report = fit_residual_scale(
                arrays.subset(arrays.glance == mode), params, smooth=smooth,
                crossfit=cfg.refit_iterations > 0, population=population, lookahead=lookahead,
                folds=cfg.crossfit_folds, pooling=cfg.crossfit_pooling,
                member_spread=cfg.member_spread)
            key = "residual_scale_glance" if mode and len(glance_modes) > 1 else "residual_scale"
            report[key] = scale_report
        if len(glance_modes) > 1:
            fusion = replace(fusion, residual_scale=scales[False],
                             residual_scale_glance=scales[True])
        else:
            fusion = replace(fusion, residual_scale=scales[glance_modes[0]])
    return fusion, params, report


def fit_calibration(models: Any, episodes: Sequence[Episode], *,
                    cfg: CalibrationConfig | None = None, role: str = "validation",
                    progress: bool = False, population: Sequence[Episode] | None = None
                    ) -> dict[str, Any]:
    """Fit every estimator's fusion parameters on labelled episodes.

    Args:
        models: the ``ModelSet`` to calibrate (not modified).
        episodes: labelled episodes the networks were not fitted on (the validation role).
        cfg: search settings.
        role: name of the episodes' role, recorded in the result.
        progress: print one line per fitted estimator kind to stderr.
        population: every labelled episode the set was made from (its train, critic and
            validation roles; never the test role), whose start poses carry the residual
            scale's intercept to the population's spread of starts
            (`hapticpose.estimation.start_spread`); None: the calibration episodes are taken as
            the population.

    Returns:
        The calibration dict to store as ``models.calibration``:
        ``{"version", "criterion", "fitted_on", "search", "estimators": {name: {"fusion": {...}}
        (+ "student_nu" for pf)}, "validation": {kind: {"loglik_per_step", ...}}, "wall_s"}``.

    Raises:
        CalibrationError: no labelled episodes.
    """
    cfg = cfg or CalibrationConfig()
    eps = sorted((ep for ep in episodes if ep.pose is not None), key=lambda e: e.content_hash)
    if not eps:
        raise CalibrationError("calibration needs labelled episodes (with a true pose); none "
                               "given")
    kept, rows = [], 0
    for ep in eps:
        if rows and rows + len(ep) > cfg.max_rows:
            continue
        kept.append(ep)
        rows += len(ep)
    t0 = time.perf_counter()
    base = FusionConfig()
    glance_modes = (True,) if models.feature_set.glance else (False, True)
    theta_floor, floor_report = False, None
    spread = getattr(getattr(models, "observation", None), "has_theta_spread", False)
    start_prior, start_report, priors = None, None, None
    if cfg.start_prior and False in glance_modes:
        source = [ep for ep in (population if population is not None else eps)
                  if ep.pose is not None]
        try:
            start_prior, start_report = fit_start_prior(
                source, floor_sigma=base.glance_sigma, columns=models.feature_set.columns)
            priors = cross_fitted_priors(start_prior, source, kept)
        except StartPriorError as exc:  # too few labelled episodes: a diffuse first pose
            start_report = {"skipped": str(exc)}
    arrays = stacked_arrays(models, kept, glance_modes, base.glance_sigma,
                            theta_floor=False if spread else None,
                            member_spread=cfg.member_spread)
    if spread and cfg.theta_floor and len(kept) >= 2:
        # the members' spread does not depend on the floor: evaluated once, above
        floored = stacked_arrays(models, kept, glance_modes, base.glance_sigma, theta_floor=True,
                                 member_spread=False)
        theta_floor, floor_report = choose_theta_floor(
            arrays, floored, cfg, np.random.default_rng(np.random.SeedSequence(cfg.seed)))
        if theta_floor:
            arrays = replace(floored, spread=arrays.spread)
    if priors is not None:
        hashes = [ep.content_hash for ep in kept]
        axes, start_report["axes"] = choose_start_prior_axes(
            arrays, with_start_priors(arrays, hashes, priors), cfg,
            np.random.default_rng(np.random.SeedSequence([cfg.seed, 1])))
        if any(axes):
            arrays = with_start_priors(arrays, hashes, priors, axes)
            start_prior = replace(start_prior, axes=tuple(axes))
        else:
            start_prior = None
    starts = None
    if population is not None and any(ep.pose is not None for ep in population):
        starts = StartSpread.of(sorted(population, key=lambda e: e.content_hash))
    seq = np.random.SeedSequence(cfg.seed)
    result: dict[str, Any] = {
        "version": CALIBRATION_VERSION,
        "criterion": "log-likelihood of the true pose (θ wrapped) under the estimate, on "
                     "episodes the networks were not fitted on, + innovation log-likelihood × "
                     f"{cfg.innovation_weight:g}; exact per-axis Kalman filter / RTS smoother "
                     "surrogate; variances inflated by an episode-wise cross-fit",
        "fitted_on": {"role": role, "episodes": len(kept), "rows": rows,
                      "glance_modes": list(glance_modes),
                      "hashes": [ep.content_hash for ep in kept]},
        "start_population": None if starts is None else {"episodes": int(starts.rows.size),
                                                         "center": starts.center.tolist()},
        "search": {"population": cfg.population, "elite": cfg.elite,
                   "iterations": cfg.iterations, "refit_iterations": cfg.refit_iterations,
                   "innovation_weight": cfg.innovation_weight, "seed": cfg.seed},
        "estimators": {}, "validation": {},
        "measurement": {"theta_floor": theta_floor},
        "start_prior": None if start_prior is None else start_prior.to_dict(),
    }
    if start_report is not None:
        result["validation"]["start_prior"] = start_report
    if floor_report is not None:
        result["validation"]["theta_floor"] = floor_report
    result["theta_hypotheses"] = hypotheses_of_stacked(arrays, glance_modes[0], seed=cfg.seed)
    hypotheses = ThetaHypotheses.from_dict(result["theta_hypotheses"]["fit"])
    # pf-modes: the causal fit again, each episode's θ read under its own hypothesis; with one
    # hypothesis those rows are the causal fit's own, so its fit is reused, not searched again
    kinds = [("causal", False, arrays), ("smoother", True, arrays)]
    if hypotheses.order > 1:
        kinds.append(("hypotheses", False, hypothesis_corrected(arrays, hypotheses)))
    for (kind, smooth, rows_of_kind), child in zip(kinds, seq.spawn(3), strict=False):
        fusion, params, report = _fit_kind(rows_of_kind, smooth, glance_modes, base, cfg,
                                           np.random.default_rng(child), starts)
        result["validation"][kind] = report
        if kind == "smoother":
            result["estimators"]["smoother"] = {"fusion": fusion.to_dict()}
        elif kind == "hypotheses":
            result["estimators"]["pf-modes"] = {"fusion": fusion.to_dict()}
        else:
            _, _, nis, _ = kalman_rows(arrays, params[None], smooth=False)
            nu = student_nu_mle(nis[0][arrays.valid])
            for name in CAUSAL_ESTIMATORS:
                result["estimators"][name] = {"fusion": fusion.to_dict()}
            result["estimators"]["pf"]["student_nu"] = nu
        if progress:
            import sys

            print(f"calibrated {kind}: log-likelihood {report['loglik_per_step']:.3f} per step "
                  f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    if hypotheses.order == 1:
        result["estimators"]["pf-modes"] = {"fusion": dict(result["estimators"]["pf"]["fusion"])}
        result["validation"]["hypotheses"] = {"same_as": "causal"}
    result["wall_s"] = time.perf_counter() - t0
    return result


def start_spread_summary(calibration: dict[str, Any]) -> dict[str, Any] | None:
    """The start-spread factors of a calibration (`hapticpose.estimation.start_spread`).

    Returns:
        ``{"population": episodes, "factors": {kind: [x, y, θ]}}`` for the episodes started
        without the glance (with it where the feature set always has it), or None when the
        calibration was fitted without a population.
    """
    population = calibration.get("start_population")
    if not population:
        return None
    factors = {}
    for kind in ("causal", "smoother"):
        report = (calibration.get("validation") or {}).get(kind) or {}
        axes = (report.get("residual_scale") or {}).get("start_spread")
        if axes:
            factors[kind] = [float(a.get("factor", 1.0)) for a in axes]
    return {"population": int(population["episodes"]), "factors": factors}


def start_prior_summary(calibration: dict[str, Any]) -> dict[str, Any] | None:
    """The start prior of a calibration (`hapticpose.estimation.start_prior`).

    Returns:
        ``{"rows", "ridge", "sigma", "episodes"}`` (``sigma`` (3,) [mm, mm, rad]; ridge None:
        the intercept alone), ``{"skipped": reason}``, or None when the calibration made no
        start prior (a set with the glance, switched off, or an older version).
    """
    report = (calibration.get("validation") or {}).get("start_prior")
    if report is None:
        return None
    if report.get("skipped"):
        return {"skipped": report["skipped"]}
    prior = calibration.get("start_prior")
    if prior is None:
        return {"skipped": "no axis was better with it"}
    return {"rows": report["chosen"]["rows"], "ridge": report["chosen"]["ridge"],
            "episodes": report["episodes"], "axes": list(prior.get("axes", [True] * 3)),
            "sigma": [float(np.sqrt(v)) for v in prior.get("variance", [])]}


def lookahead_summary(calibration: dict[str, Any]) -> dict[str, Any] | None:
    """The smoother's look-ahead of a calibration (`choose_lookahead`).

    Returns:
        ``{"steps": L or None, "seconds": s or None, "skipped": reason or None}`` (None steps:
        the whole episode), or None when the calibration made no choice (fitted without it,
        or by an older version).
    """
    report = ((calibration.get("validation") or {}).get("smoother") or {}).get("lookahead")
    if report is None:
        return None
    return {"steps": report.get("steps"), "seconds": report.get("seconds"),
            "skipped": report.get("skipped")}


def theta_floor_summary(calibration: dict[str, Any]) -> dict[str, Any] | None:
    """Whether a calibration floored θ's variance at Γ's own spread (`choose_theta_floor`).

    Returns:
        ``{"kept", "gain_per_theta_step", "se_per_theta_step"}``, or None when the calibration
        made no choice (not offered, a Γ without the spread, or an older version).
    """
    report = (calibration.get("validation") or {}).get("theta_floor")
    if report is None:
        return None
    return {"kept": bool(report.get("theta_floor")),
            "gain_per_theta_step": report.get("gain_per_theta_step"),
            "se_per_theta_step": report.get("se_per_theta_step")}


@dataclass(frozen=True)
class RecalibrateConfig:
    """Options of ``hapticpose calibrate``.

    Attributes:
        models: the model set to read (never modified).
        data: files or directories of labelled episodes.
        out: the calibrated copy to write (must not be ``models`` nor inside it).
        estimators: estimators scored before and after.
        seed: seed of the search and of the particle filter.
        progress: progress on stderr.
        role: keep only the episodes of this role of the set's own split (its manifest's
            ``data.roles``), e.g. ``validation`` to re-fit as ``train`` did; None: every
            labelled episode given.
        crossfit_pooling: `CalibrationConfig.crossfit_pooling`.
    """

    models: str
    data: Sequence[str]
    out: str
    estimators: Sequence[str] = ("pf", "fixed-lag", "smoother")
    seed: int = 0
    progress: bool = True
    role: str | None = None
    crossfit_pooling: str = CROSSFIT_POOLING


def recalibrate(cfg: RecalibrateConfig) -> dict[str, Any]:
    """Re-fit only the calibration of a model set on labelled episodes; write a copy.

    The networks are not retrained. Before/after figures are on the same episodes (the ones
    the calibration is fitted on).

    Returns:
        ``{"models", "out", "episodes", "rows", "calibration_s", "crossfit", "start_spread",
        "before": {name: metrics}, "after": {name: metrics}}``; ``crossfit`` is False when fewer
        than `CROSSFIT_MIN_EPISODES` episodes left the variances uninflated; ``start_spread`` is
        `start_spread_summary` (None without ``role``).

    Raises:
        CalibrationError: ``out`` would overwrite the input set, fewer than
            `MIN_RECALIBRATION_EPISODES` labelled episodes, or the models need the glance and an
            episode has no pose.
    """
    from pathlib import Path

    from hapticpose.data import check_output
    from hapticpose.data.loader import load_episodes
    from hapticpose.estimation.evaluation import score_estimators
    from hapticpose.estimation.models import ModelSet

    search_cfg = CalibrationConfig(seed=cfg.seed, crossfit_pooling=cfg.crossfit_pooling)
    src, dst = Path(cfg.models).resolve(), Path(cfg.out).resolve()
    if dst == src or src in dst.parents:
        raise CalibrationError(f"{cfg.out}: --out must be a new directory, not the input model "
                               f"set {cfg.models} or a folder inside it")
    check_output(cfg.out, inputs=cfg.data, models=[cfg.models], kind="modelset")
    models = ModelSet.load(src)
    episodes = [ep for ep in load_episodes(list(cfg.data)).episodes if ep.pose is not None]
    population = None
    where = ", ".join(map(str, cfg.data))
    if cfg.role is not None:
        roles = (models.manifest.get("data") or {}).get("roles") or {}
        if cfg.role not in roles:
            raise CalibrationError(f"{cfg.models}: the model set records no {cfg.role!r} role "
                                   f"(it has: {', '.join(sorted(roles)) or 'none'})")
        wanted = set(roles[cfg.role])
        made_from = set().union(*(roles.get(r, ()) for r in POPULATION_ROLES))
        population = [ep for ep in episodes if ep.content_hash in made_from]
        episodes = [ep for ep in episodes if ep.content_hash in wanted]
        where = f"{cfg.role} role of {cfg.models} in {where}"
    if len(episodes) < MIN_RECALIBRATION_EPISODES:
        raise CalibrationError(f"calibrate needs at least {MIN_RECALIBRATION_EPISODES} labelled "
                               f"episodes (with a true pose), found {len(episodes)} below {where}:"
                               f" one episode cannot show how much episodes differ")

    def scores(ms: Any) -> dict[str, Any]:
        return score_estimators(ms, cfg.estimators, episodes, cfg.seed, cfg.progress)

    before = scores(models)
    t0 = time.perf_counter()
    models.calibration = fit_calibration(models, episodes, cfg=search_cfg,
                                         role=(cfg.role or "calibrate") + ": " + where,
                                         progress=cfg.progress, population=population)
    wall = time.perf_counter() - t0
    after = scores(models)
    models.save(dst)
    return {"models": str(src), "out": str(dst), "episodes": len(episodes),
            "rows": int(sum(len(e) for e in episodes)), "calibration_s": wall,
            "crossfit": len(episodes) >= CROSSFIT_MIN_EPISODES,
            "start_spread": start_spread_summary(models.calibration),
            "smoother_lookahead": lookahead_summary(models.calibration),
            "theta_floor": theta_floor_summary(models.calibration),
            "start_prior": start_prior_summary(models.calibration),
            "before": before, "after": after}


__all__ = ["CAUSAL_ESTIMATORS", "POPULATION_ROLES", "CalibrationConfig", "CalibrationError",
           "RecalibrateConfig", "choose_lookahead", "choose_theta_floor", "fit_calibration",
           "lookahead_summary",
           "choose_start_prior_axes", "recalibrate", "search", "shortest_within_one_se",
           "start_prior_summary",
           "start_spread_summary",
           "student_nu_mle", "theta_floor_summary"]
