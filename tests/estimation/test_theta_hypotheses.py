"""θ hypotheses: the EM fit recovers known priors and scales, the order test picks K = 2 only where
θ is ambiguous, and the particle filter that carries them keeps both modes."""

import math
import warnings

import numpy as np
import pytest
from conftest import FakeModels, episode_from_synthetic
from reference import make_synthetic

from hapticpose.data.episode import wrap_angle
from hapticpose.estimation.filters.particle_modes import (
    HypothesisFilterConfig,
    HypothesisFilterCore,
    bank_predict,
    bank_update,
    mode_summary,
)
from hapticpose.estimation.fusion import EstimatorConfigError, FusionConfig
from hapticpose.estimation.metrics import mean_log_likelihood, mixture_log_likelihood
from hapticpose.estimation.registry import make_estimator
from hapticpose.estimation.theta_hypotheses import (
    ThetaHypotheses,
    episode_log_likelihood,
    fit_theta_hypotheses,
    row_log_likelihoods,
)
from hapticpose.estimation.trajectory import Trajectory

OPTIONS = dict(bias_fraction=0.9, bias_tau_s=10.0, motion_scale=1.0, measurement_scale=1.0)


def _episodes(rng, n, prior, scale, offset_sd=0.0, outlier=0.0):
    """Residuals of n episodes: each flipped by π with prob prior[1], then a constant offset,
    Gaussian noise of scale × σ and a share of uniform rows."""
    residuals, sigmas = [], []
    for _ in range(n):
        T = int(rng.integers(80, 200))
        s = rng.uniform(0.5, 1.5, T)
        k = rng.choice(2, p=prior)
        e = k * np.pi + rng.normal(0, offset_sd) * scale + rng.normal(0, 1, T) * scale * s
        bad = rng.random(T) < outlier
        e[bad] = rng.uniform(-np.pi, np.pi, bad.sum())
        residuals.append(wrap_angle(e))
        sigmas.append(s)
    return residuals, sigmas


def test_fit_recovers_a_known_flip_prior_scale_and_outlier_share():
    rng = np.random.default_rng(0)
    residuals, sigmas = _episodes(rng, 60, (0.7, 0.3), 0.2, outlier=0.1)
    hyp, report = fit_theta_hypotheses(residuals, sigmas)
    assert report["order"] == 2
    assert report["heldout_loglik_per_row"]["2"] > report["heldout_loglik_per_row"]["1"]
    assert hyp.prior[0] == pytest.approx(0.7, abs=0.12)
    assert hyp.theta_scale == pytest.approx(0.2, rel=0.1)
    assert hyp.outlier == pytest.approx(0.1, abs=0.03)


def test_an_unambiguous_theta_keeps_one_hypothesis_and_the_constant_share_is_measured():
    rng = np.random.default_rng(1)
    residuals, sigmas = _episodes(rng, 60, (1.0, 0.0), 0.1, offset_sd=1.0)
    hyp, report = fit_theta_hypotheses(residuals, sigmas)
    assert report["order"] == 1 and hyp.order == 1
    # offset variance 1 and row variance 1 (in units of c σ, σ ≈ 1): half is episode-constant
    assert hyp.constant_share == pytest.approx(0.5, abs=0.15)


def test_episode_log_likelihood_is_the_marginal_over_the_hypothesis():
    rng = np.random.default_rng(2)
    e, s = rng.normal(0, 0.3, 20), rng.uniform(0.5, 1, 20)
    hyp = ThetaHypotheses(prior=(0.6, 0.4), theta_scale=0.4, outlier=0.1)
    rows = row_log_likelihoods(e, s, 2, 0.4, 0.1)
    for k, o in enumerate((0.0, -np.pi)):
        r = wrap_angle(e - o)
        dens = 0.9 * np.exp(-0.5 * (r / (0.4 * s)) ** 2) / (0.4 * s * math.sqrt(2 * math.pi)) \
            + 0.1 / (2 * math.pi)
        np.testing.assert_allclose(rows[:, k], np.log(dens), rtol=1e-12)
    expect = np.log(0.6 * np.exp(rows[:, 0].sum()) + 0.4 * np.exp(rows[:, 1].sum()))
    assert episode_log_likelihood([e], [s], hyp)[0] == pytest.approx(expect, rel=1e-12)


def test_round_trip_and_bad_values_are_one_line_errors():
    hyp = ThetaHypotheses(prior=(0.5, 0.5), theta_scale=0.3, outlier=0.2, constant_share=0.4)
    assert ThetaHypotheses.from_dict(hyp.to_dict()) == hyp
    with pytest.raises(ValueError, match="theta_scale"):
        ThetaHypotheses.from_dict({"prior": [1.0], "theta_scale": -1})
    with pytest.raises(ValueError, match="missing key 'theta_scale'"):
        ThetaHypotheses.from_dict({"prior": [1.0]})
    with pytest.raises(ValueError, match="summing to 1"):
        ThetaHypotheses(prior=(0.5, 0.2), theta_scale=1.0)
    with pytest.raises(ValueError, match="need episodes"):
        fit_theta_hypotheses([], [])
    one, report = fit_theta_hypotheses([np.full(3, 0.1)], [np.ones(3)])
    assert one.order == 1 and report["order"] == 1
    with pytest.raises(ValueError, match="episode 1"):
        fit_theta_hypotheses([np.zeros(3), np.zeros(3)], [np.ones(3), np.zeros(3)])


def test_bank_update_is_the_kalman_update_without_outliers_and_mixes_with_them():
    rng = np.random.default_rng(3)
    A = rng.normal(0, 0.3, (3, 3))
    P = np.repeat((A @ A.T + 0.1 * np.eye(3))[None], 2, axis=0)
    x = rng.normal(0, 0.2, (2, 3))
    offsets = np.array([0.0, -np.pi])
    lw = np.log([0.5, 0.5])
    H = np.ones(3)
    x1, P1, lw1 = bank_update(x, P, lw, 0.4, 0.05, offsets, 0.0)
    for k in range(2):
        nu = wrap_angle(0.4 - offsets[k] - x[k] @ H)
        s = H @ P[k] @ H + 0.05
        K = P[k] @ H / s
        np.testing.assert_allclose(x1[k], x[k] + K * nu, atol=1e-12)
        np.testing.assert_allclose(P1[k], P[k] - np.outer(K, K) * s, atol=1e-12)
    # hypothesis weights: the predictive densities, normalised
    s = np.array([H @ P[k] @ H + 0.05 for k in range(2)])
    nu = wrap_angle(0.4 - offsets - x @ H)
    dens = np.exp(-0.5 * nu ** 2 / s) / np.sqrt(2 * np.pi * s)
    np.testing.assert_allclose(np.exp(lw1), dens / dens.sum(), rtol=1e-10)
    # a far-off reading with an outlier share barely moves the state
    tight = np.repeat(1e-3 * np.eye(3)[None], 2, axis=0)
    x2, P2, _ = bank_update(x, tight, lw, x[0] @ H + 2.5, 1e-4, np.zeros(2), 0.1)
    assert np.abs(x2[0] - x[0]).max() < 1e-6 and np.abs(P2 - tight).max() < 1e-6
    x3, _, _ = bank_update(x, tight, lw, x[0] @ H + 2.5, 1e-4, np.zeros(2), 0.0)
    assert np.abs(x3[0] - x[0]).max() > 0.5  # without the outlier share it would follow


def test_bank_predict_moves_theta_and_decays_the_ar_bias():
    x = np.array([[0.1, 0.2, 0.3]])
    P = np.diag([0.01, 0.02, 0.03])[None]
    x1, P1 = bank_predict(x, P, 0.05, 0.001, 0.9, 0.03)
    np.testing.assert_allclose(x1, [[0.15, 0.2, 0.27]])
    np.testing.assert_allclose(np.diag(P1[0]), [0.011, 0.02, 0.81 * 0.03 + 0.19 * 0.03])


def test_mode_summary_keeps_the_dominant_theta_and_the_spread_over_modes():
    theta = np.array([0.3, 0.3 - np.pi])
    var = np.array([0.01, 0.02])
    w = np.array([0.7, 0.3])
    mean, cov, modes, covs = mode_summary(np.array([5.0, -2.0]), np.diag([1.0, 4.0]), theta, var,
                                          w)
    assert mean[2] == pytest.approx(0.3)           # the dominant mode's θ, not a mean across
    np.testing.assert_allclose(modes[:, 2], wrap_angle(theta))
    assert cov[2, 2] == pytest.approx(0.7 * 0.01 + 0.3 * (0.02 + np.pi ** 2))
    np.testing.assert_allclose(covs[:, 2, 2], var)
    assert cov[0, 2] == 0.0 and np.allclose(covs[:, :2, :2], np.diag([1.0, 4.0]))


def _flipped(seed=5):
    syn = make_synthetic(250, np.random.default_rng(seed), fraction=0.9, tau_s=10.0,
                         theta0=0.4)
    syn.z[:, 2] = wrap_angle(syn.z[:, 2] + np.pi)  # the haptics read θ + π
    ep = episode_from_synthetic(syn)
    models = FakeModels(syn.R[0], syn.Q[0])
    models.calibration = {
        "theta_hypotheses": {"fit": {"prior": [0.6, 0.4], "theta_scale": 1.0, "outlier": 0.05}},
        "estimators": {"pf-modes": {"fusion": FusionConfig.from_options(**OPTIONS).to_dict()}}}
    return syn, ep, models


def _quiet(name, models, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return make_estimator(name, models, **kw)


def test_pf_modes_keeps_both_readings_of_a_flipped_theta_and_beats_the_single_theta_pf():
    syn, ep, models = _flipped()
    traj = _quiet("pf-modes", models, seed=1, n_particles=1000, **OPTIONS).estimate(ep)
    assert traj.modes.shape == (len(ep), 2, 3) and traj.mode_covs.shape == (len(ep), 2, 3, 3)
    np.testing.assert_allclose(traj.mode_weights.sum(axis=1), 1.0)
    late = slice(50, None)
    # the haptics cannot tell: both hypotheses keep weight
    assert 0.15 < traj.mode_weights[late, 0].mean() < 0.85
    # the truth sits in one of them
    nearest = np.min(np.abs(wrap_angle(traj.modes[late, :, 2] - syn.s[late, 2:3])), axis=1)
    sd = np.sqrt(traj.mode_covs[late, 0, 2, 2])
    assert np.mean(nearest < 3 * sd) > 0.9
    pf = _quiet("pf", models, seed=1, n_particles=1000, **OPTIONS).estimate(ep)
    ll_modes = mixture_log_likelihood(traj.modes, traj.mode_weights, traj.mode_covs, syn.s)
    assert ll_modes > mean_log_likelihood(pf.mean, pf.cov, syn.s) + 5.0


def test_pf_modes_with_the_glance_settles_on_the_true_reading():
    syn, ep, models = _flipped()
    traj = _quiet("pf-modes", models, seed=2, n_particles=1000, **OPTIONS).estimate(
        ep, glance=syn.s[0])
    assert traj.mode_weights[-1].max() > 0.9
    err = np.abs(wrap_angle(traj.mean[50:, 2] - syn.s[50:, 2]))
    assert np.mean(err < 3 * np.sqrt(traj.cov[50:, 2, 2])) > 0.9


@pytest.mark.parametrize("glance", [False, True])
def test_pf_modes_batch_equals_online_and_a_seed_repeats(glance):
    syn, ep, models = _flipped()
    g = syn.s[0] if glance else None
    kw = dict(seed=3, n_particles=500, **OPTIONS,
              residual_scale={"tau_s": [2.0, 4.0, 1.0], "intercept": [0.2, 0.1, 0.3],
                              "slope": [0.5, 0.4, 0.8]})
    batch = _quiet("pf-modes", models, **kw).estimate(ep, glance=g)
    online = _quiet("pf-modes", models, **kw).estimate_online(ep, glance=g)
    np.testing.assert_allclose(batch.mean, online.mean, atol=1e-6)
    np.testing.assert_allclose(batch.cov, online.cov, rtol=1e-5, atol=1e-9)
    again = _quiet("pf-modes", models, **kw).estimate(ep, glance=g)
    np.testing.assert_array_equal(again.modes, batch.modes)


def test_core_position_is_the_particle_filters_and_the_glance_picks_the_hypothesis():
    syn, ep, models = _flipped()
    pf = _quiet("pf", models, seed=4, n_particles=500, **OPTIONS).estimate(ep)
    pm = _quiet("pf-modes", models, seed=4, n_particles=500, **OPTIONS).estimate(ep)
    np.testing.assert_array_equal(pm.mean[:, :2], pf.mean[:, :2])
    np.testing.assert_allclose(pm.cov[:, :2, :2], pf.cov[:, :2, :2])
    cfg = HypothesisFilterConfig(n_particles=200, student_nu=None,
                                 hypotheses=ThetaHypotheses(prior=(0.5, 0.5), theta_scale=1.0))
    core = HypothesisFilterCore(cfg, np.random.default_rng(0))
    core.reset(glance=np.array([0.0, 0.0, 0.5]))
    for _ in range(3):
        core.step(np.array([0.0, 0.0, 0.5 + np.pi]), np.diag([1.0, 1.0, 0.01]),
                  np.zeros(3), np.diag([0.01, 0.01, 1e-4]))
    modes, weights, _ = core.last_modes
    assert weights[1] > 0.99 and modes[1, 2] == pytest.approx(0.5, abs=0.05)


def test_pf_modes_needs_the_hypotheses_in_the_calibration():
    syn = make_synthetic(20, np.random.default_rng(0))
    with pytest.raises(EstimatorConfigError, match="hapticpose calibrate"):
        _quiet("pf-modes", FakeModels(syn.R[0], syn.Q[0]))


def test_mixture_log_likelihood_of_one_mode_is_the_gaussian_one_and_shapes_are_checked():
    rng = np.random.default_rng(6)
    mean = rng.normal(0, 1, (30, 3))
    cov = np.tile(np.diag([2.0, 3.0, 0.1]), (30, 1, 1))
    truth = mean + rng.normal(0, 0.5, (30, 3))
    assert mixture_log_likelihood(mean[:, None], np.ones((30, 1)), cov[:, None], truth) == \
        pytest.approx(mean_log_likelihood(mean, cov, truth), rel=1e-12)
    with pytest.raises(ValueError, match="come together"):
        Trajectory(mean, cov, modes=mean[:, None])
    with pytest.raises(ValueError, match="mode_weights"):
        Trajectory(mean, cov, modes=mean[:, None], mode_weights=np.ones((30, 2)),
                   mode_covs=cov[:, None])


def test_hypothesis_corrected_reads_every_episode_under_its_own_hypothesis():
    from hapticpose.estimation.calibration_surrogate import stacked_arrays
    from hapticpose.estimation.theta_hypotheses import hypothesis_corrected

    rng = np.random.default_rng(7)
    episodes = []
    for i in range(6):
        syn = make_synthetic(60, rng, theta0=0.3 * i)
        if i % 2:
            syn.z[:, 2] = wrap_angle(syn.z[:, 2] + np.pi)
        episodes.append(episode_from_synthetic(syn))
    models = FakeModels(syn.R[0], syn.Q[0])
    arrays = stacked_arrays(models, episodes, (False, True), FusionConfig().glance_sigma)
    fixed = hypothesis_corrected(arrays, ThetaHypotheses(prior=(0.5, 0.5), theta_scale=1.0,
                                                         outlier=0.01))
    theta = arrays.axis == 2
    err = np.abs(wrap_angle(np.where(arrays.valid, fixed.z - fixed.truth, 0.0)))
    before = np.abs(wrap_angle(np.where(arrays.valid, arrays.z - arrays.truth, 0.0)))
    assert err[theta].max() < 1.0 and before[theta].max() > 2.5
    np.testing.assert_array_equal(fixed.z[~theta], arrays.z[~theta])
    first = fixed.first[theta]
    gap = fixed.glance_value[theta] - fixed.z[theta][np.arange(theta.sum()), first]
    assert np.abs(gap).max() < 1.0          # the glance moved to the corrected branch
    same = hypothesis_corrected(arrays, ThetaHypotheses(prior=(1.0,), theta_scale=1.0))
    np.testing.assert_array_equal(same.z, arrays.z)


def test_a_glance_start_without_a_measurement_still_gets_the_error_prior():
    cfg = HypothesisFilterConfig(n_particles=100, student_nu=None,
                                 hypotheses=ThetaHypotheses(prior=(1.0,), theta_scale=1.0),
                                 theta_constant_share=0.5, theta_ar_share=0.3)
    core = HypothesisFilterCore(cfg, np.random.default_rng(0))
    core.reset(glance=np.array([0.0, 0.0, 0.2]))
    nan = np.full(3, np.nan)
    core.step(nan, np.full((3, 3), np.nan), None, None)
    core.step(np.array([0.0, 0.0, 0.2]), np.diag([1.0, 1.0, 0.04]), np.zeros(3),
              np.diag([0.01, 0.01, 1e-4]))
    # the constant error's prior 0.5 × 0.04, halved by the one update (zero if it were never set)
    assert core.bank_P[0, 1, 1] == pytest.approx(0.0106, rel=0.05)
