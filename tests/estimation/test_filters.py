"""Particle filter (pure functions and class) and UKF against the exact Kalman filter."""

import numpy as np
import pytest
from filterpy.monte_carlo import systematic_resample as filterpy_systematic
from reference import kalman_rts, make_synthetic

from hapticpose.estimation.filters import pf_core
from hapticpose.estimation.filters.particle import ParticleFilterConfig, ParticleFilterCore
from hapticpose.estimation.filters.ukf import UKFConfig, UKFCore
from hapticpose.estimation.fusion import (
    EstimatorConfigError,
    FusionConfig,
    prepare_arrays,
    run_causal,
)
from hapticpose.factors.error_process import BiasProcess


def _fusion(fraction, constant=0.0):
    return FusionConfig(bias=BiasProcess(fraction=fraction, tau_s=10.0,
                                         constant_fraction=constant), motion_scale=1.0,
                        measurement_scale=1.0)


def _arrays(syn, cfg, z=None, time=None):
    return prepare_arrays(syn.z if z is None else z, syn.R, syn.delta, syn.Q,
                          syn.time if time is None else time, cfg)


def _pf(fraction, seed=0, **kw):
    cfg = ParticleFilterConfig(fusion=_fusion(fraction), **kw)
    return ParticleFilterCore(cfg, np.random.default_rng(seed))


# --- pure functions -------------------------------------------------------------------------
def test_systematic_resample_agrees_with_filterpy():
    rng = np.random.default_rng(0)
    w = rng.random(500)
    w /= w.sum()
    offset = 0.3141
    ours = pf_core.systematic_indices(w, (offset + np.arange(500)) / 500)

    state = np.random.get_state()
    try:
        np.random.seed(0)
        u = np.random.random()
        np.random.seed(0)
        theirs = filterpy_systematic(w)
    finally:
        np.random.set_state(state)
    np.testing.assert_array_equal(pf_core.systematic_indices(w, (u + np.arange(500)) / 500),
                                  theirs)
    assert ours.min() >= 0 and ours.max() < 500


def test_ess_and_log_weight_normalisation():
    lw = np.log(np.array([1.0, 1.0, 1.0, 1.0]))
    assert pf_core.effective_sample_size(lw) == pytest.approx(4.0)
    lw = np.array([0.0, -1e4, -1e4, -1e4])  # would underflow in linear space
    assert pf_core.effective_sample_size(lw) == pytest.approx(1.0)
    assert np.exp(pf_core.normalize_log_weights(np.array([-1000.0, -1001.0]))).sum() == \
        pytest.approx(1.0)


def test_circular_mean_across_pi():
    p = np.zeros((4, 3))
    p[:, 2] = [np.pi - 0.1, -np.pi + 0.1, np.pi - 0.05, -np.pi + 0.05]
    mean, cov = pf_core.weighted_mean_cov(p, np.zeros(4))
    assert abs(abs(mean[2]) - np.pi) < 1e-9
    assert cov[2, 2] == pytest.approx(np.mean(np.array([0.1, 0.1, 0.05, 0.05]) ** 2))


def test_student_t_is_heavier_tailed_than_gaussian():
    r = np.array([[1.0, 0, 0], [10.0, 0, 0]])
    g = pf_core.log_likelihood(r, np.eye(3), None)
    t = pf_core.log_likelihood(r, np.eye(3), 5.0)
    assert (g[0] - g[1]) > 4 * (t[0] - t[1])


def test_optimal_proposal_is_the_gaussian_posterior():
    rng = np.random.default_rng(1)
    n = 200_000
    prev = np.zeros((n, 3))
    Q, S = np.diag([1.0, 2.0, 0.1]), np.diag([2.0, 1.0, 0.1])
    z = np.array([3.0, -3.0, 0.3])
    out, m2 = pf_core.optimal_proposal(prev, np.zeros(3), Q, z, np.zeros((n, 3)), S, rng)
    post_cov = np.linalg.inv(np.linalg.inv(Q) + np.linalg.inv(S))
    np.testing.assert_allclose(out.mean(0), post_cov @ np.linalg.solve(S, z), atol=0.01)
    np.testing.assert_allclose(np.cov(out.T), post_cov, atol=0.01)
    assert m2[0] == pytest.approx(z @ np.linalg.solve(Q + S, z))


# --- the filters against the Kalman filter ----------------------------------------------------
@pytest.mark.parametrize("fraction", [0.0, 0.9])
def test_particle_filter_approaches_kalman_filter(fraction):
    syn = make_synthetic(300, np.random.default_rng(1), fraction=fraction)
    xf, Pf, _, _ = kalman_rts(syn)
    mean, cov = run_causal(_pf(fraction, student_nu=None), _arrays(syn, _fusion(fraction)))
    sd = np.sqrt(np.diagonal(Pf, 0, 1, 2))
    z = (mean - xf) / sd
    # Monte-Carlo error of 2,000 particles (larger without the bias: a narrow posterior)
    assert np.sqrt(np.mean(z ** 2)) < (0.1 if fraction else 0.25)
    ratio = np.diagonal(cov, 0, 1, 2) / np.diagonal(Pf, 0, 1, 2)
    assert 0.85 < np.median(ratio) < 1.15


@pytest.mark.parametrize("fraction", [0.0, 0.9])
def test_ukf_matches_kalman_filter(fraction):
    syn = make_synthetic(300, np.random.default_rng(1), fraction=fraction)
    xf, Pf, _, _ = kalman_rts(syn)
    mean, cov = run_causal(UKFCore(UKFConfig(fusion=_fusion(fraction))),
                           _arrays(syn, _fusion(fraction)))
    assert np.abs(mean - xf).max() < 1e-5
    np.testing.assert_allclose(cov, Pf, rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("glance", [False, True])
def test_filters_with_constant_bias_component_match_kalman(glance):
    syn = make_synthetic(300, np.random.default_rng(7), fraction=0.45, constant_fraction=0.45)
    fusion = _fusion(0.45, 0.45)
    g = syn.s[0] if glance else None
    xf, Pf, _, _ = kalman_rts(syn, glance=g, glance_cov=fusion.glance_cov)
    ukf = UKFCore(UKFConfig(fusion=fusion))
    ukf.reset(g)
    mean, cov = run_causal(ukf, _arrays(syn, fusion))
    assert np.abs(mean - xf).max() < 1e-5
    np.testing.assert_allclose(cov, Pf, rtol=1e-5, atol=1e-12)
    pf = ParticleFilterCore(ParticleFilterConfig(fusion=fusion, student_nu=None),
                            np.random.default_rng(0))
    pf.reset(g)
    mean, cov = run_causal(pf, _arrays(syn, fusion))
    sd = np.sqrt(np.diagonal(Pf, 0, 1, 2))
    assert np.sqrt(np.mean(((mean - xf) / sd) ** 2)) < 0.15
    assert 0.8 < np.median(np.diagonal(cov, 0, 1, 2) / np.diagonal(Pf, 0, 1, 2)) < 1.2


def test_same_seed_same_result_and_different_seed_differs():
    syn = make_synthetic(100, np.random.default_rng(2), fraction=0.9)
    a = run_causal(_pf(0.9, seed=7), _arrays(syn, _fusion(0.9)))[0]
    b = run_causal(_pf(0.9, seed=7), _arrays(syn, _fusion(0.9)))[0]
    c = run_causal(_pf(0.9, seed=8), _arrays(syn, _fusion(0.9)))[0]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("make", ["pf", "ukf"])
def test_theta_near_pi_wraps(make):
    syn = make_synthetic(150, np.random.default_rng(4), fraction=0.9, theta0=np.pi - 0.02)
    xf, Pf, _, _ = kalman_rts(syn)
    z = syn.z.copy()
    z[:, 2] = (z[:, 2] + np.pi) % (2 * np.pi) - np.pi
    core = _pf(0.9, student_nu=None) if make == "pf" else UKFCore(UKFConfig(fusion=_fusion(0.9)))
    mean, _ = run_causal(core, _arrays(syn, _fusion(0.9), z=z))
    err = (mean[:, 2] - xf[:, 2] + np.pi) % (2 * np.pi) - np.pi
    # A wrap bug would show as ~2π; the PF's Monte-Carlo error stays well inside its σ.
    tol = 0.5 * np.sqrt(Pf[:, 2, 2]) if make == "pf" else 1e-5
    assert (np.abs(err) < tol).all()
    assert (np.abs(mean[:, 2]) <= np.pi).all()


@pytest.mark.parametrize("make", ["pf", "ukf"])
def test_nan_gap_and_jump_do_not_corrupt_filters(make):
    syn = make_synthetic(300, np.random.default_rng(5), fraction=0.9)
    z = syn.z.copy()
    z[50] = np.nan
    z[120] += [80.0, -80.0, 1.0]
    time = syn.time.copy()
    time[200:] += 3.0
    core = _pf(0.9) if make == "pf" else UKFCore(UKFConfig(fusion=_fusion(0.9)))
    mean, cov = run_causal(core, _arrays(syn, _fusion(0.9), z=z, time=time))
    assert np.isfinite(mean).all() and np.isfinite(cov).all()
    if make == "pf":  # heavy tail + gated proposal: the jump barely moves the PF
        clean, _ = run_causal(_pf(0.9), _arrays(syn, _fusion(0.9)))
        assert np.abs(mean[120, :2] - clean[120, :2]).max() < 3.0
    assert np.abs(mean[-1, :2] - syn.s[-1, :2]).max() < 15.0


def test_particle_filter_recovers_from_weight_collapse():
    syn = make_synthetic(200, np.random.default_rng(6), fraction=0.9)
    z = syn.z.copy()
    s = syn.s.copy()
    z[100:] += [60.0, 0.0, 0.0]   # the object really slipped: every later row is shifted
    s[100:] += [60.0, 0.0, 0.0]
    core = _pf(0.9)
    mean, _ = run_causal(core, _arrays(syn, _fusion(0.9), z=z))
    assert core.reseeds >= 1
    assert np.abs(mean[-1, 0] - s[-1, 0]) < 15.0


def test_bad_config_is_a_clear_error():
    with pytest.raises(EstimatorConfigError):
        ParticleFilterConfig(n_particles=1)
    with pytest.raises(EstimatorConfigError, match="unknown estimator option"):
        FusionConfig.from_options(bogus=1)
    cfg = FusionConfig.from_options(bias_fraction=0.5, robust_kernel="cauchy", motion_scale=2.0)
    assert cfg.bias.fraction == 0.5 and cfg.robust.kernel == "cauchy"


def test_reseed_after_a_slip_keeps_the_learned_bias():
    """With a glance the bias is known; after a slip the re-seeded cloud must keep it.

    Re-seeding with the bias reset to zero puts the cloud on the biased measurement (an error
    of the whole bias, 12 mm here) for the rest of the episode.
    """
    syn = make_synthetic(260, np.random.default_rng(8), fraction=0.9, tau_s=100.0)
    z = syn.z + [12.0, -12.0, 0.0]  # a large but slowly varying bias
    s = syn.s.copy()
    z[100:] += [60.0, 0.0, 0.0]    # the object slipped
    s[100:] += [60.0, 0.0, 0.0]
    cfg = ParticleFilterConfig(fusion=FusionConfig(
        bias=BiasProcess(fraction=0.9, tau_s=100.0), motion_scale=1.0, measurement_scale=1.0))
    core = ParticleFilterCore(cfg, np.random.default_rng(0))
    core.reset(syn.s[0])
    mean, _ = run_causal(core, _arrays(syn, cfg.fusion, z=z))
    assert core.reseeds >= 1
    err = np.linalg.norm(mean[130:, :2] - s[130:, :2], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 5.0


def test_fast_wrap_agrees_with_wrap_angle():
    from hapticpose.data.episode import wrap_angle

    x = np.random.default_rng(3).uniform(-40.0, 40.0, 5000)
    d = pf_core.wrap_fast(x) - wrap_angle(x)
    assert np.all(np.isclose(d, 0.0, atol=1e-12) | np.isclose(np.abs(d), 2 * np.pi))
    assert np.abs(pf_core.wrap_fast(x)).max() <= np.pi + 1e-12


def test_mean_of_a_cloud_straddling_pi_is_circular():
    rng = np.random.default_rng(4)
    theta = np.pi - 0.05 + rng.normal(0.0, 0.03, 4000)
    particles = np.column_stack([rng.normal(size=4000), rng.normal(size=4000), theta])
    particles[::2, 2] -= 2 * np.pi  # half the cloud on the other branch
    mean, cov = pf_core.weighted_mean_cov(particles, np.zeros(4000))
    assert abs(mean[2] - (np.pi - 0.05)) < 3e-3
    assert np.sqrt(cov[2, 2]) == pytest.approx(0.03, rel=0.1)


def test_a_cloud_that_barely_knows_theta_says_so():
    from hapticpose.data.episode import wrap_angle

    rng = np.random.default_rng(9)
    n = 20000
    xy = rng.normal(size=(n, 2))
    lw = np.zeros(n)
    lw[0] = 1e-6  # the heaviest particle anchors θ's mean: put it at the mode
    for sigma in (1.2, 1.7):  # wrapped Gaussians: their σ is the answer
        theta = wrap_angle(0.7 + rng.normal(0.0, sigma, n))
        theta[0] = 0.7
        mean, cov = pf_core.weighted_mean_cov(np.column_stack([xy, theta]), lw)
        if sigma > 1.5:  # the variance of wrapped deviations understates a wide cloud
            assert np.mean(wrap_angle(theta - 0.7) ** 2) < 0.85 * sigma ** 2
        assert np.sqrt(cov[2, 2]) == pytest.approx(sigma, rel=0.05)
        assert abs(wrap_angle(mean[2] - 0.7)) < 0.15
        assert np.linalg.eigvalsh(cov).min() > 0
    # no knowledge of θ: the uniform circle's variance, whose 95 % interval holds every angle
    mean, cov = pf_core.weighted_mean_cov(np.column_stack([xy, rng.uniform(-np.pi, np.pi, n)]),
                                          np.zeros(n))
    assert cov[2, 2] == pytest.approx(np.pi ** 2 / 3, rel=0.02)
    assert 1.96 * np.sqrt(cov[2, 2]) > np.pi and np.linalg.eigvalsh(cov).min() > 0
    theta = wrap_angle(0.7 + rng.normal(0.0, 0.2, n))  # narrow: the plain wrapped moments
    mean, cov = pf_core.weighted_mean_cov(np.column_stack([xy, theta]), np.zeros(n))
    assert cov[2, 2] == pytest.approx(np.mean(wrap_angle(theta - mean[2]) ** 2), rel=1e-12)


def test_rows_times_is_the_row_product_bit_for_bit_and_column_major():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(2000, 3))
    for A in (rng.normal(size=(3, 3)), rng.normal(size=(6, 3))):
        for rows in (x, np.asfortranarray(x)):
            out = pf_core.rows_times(rows, A)
            np.testing.assert_array_equal(out, x @ A.T)
            assert out.flags.f_contiguous


def test_filter_keeps_its_particles_column_major_and_layout_does_not_change_numbers():
    syn = make_synthetic(80, np.random.default_rng(6), fraction=0.9)
    cfg = ParticleFilterConfig(fusion=_fusion(0.9), n_particles=500)
    core = ParticleFilterCore(cfg, np.random.default_rng(0))
    run_causal(core, _arrays(syn, cfg.fusion))
    assert core.resamples > 0  # the resampled arrays are column-major again too
    assert core.particles.flags.f_contiguous and core.bias.flags.f_contiguous
    p, b = core.particles, core.bias
    args = (np.ones(3), 0.1 * np.eye(3), np.zeros(3), b, np.eye(3))
    a = pf_core.optimal_proposal(p, *args, np.random.default_rng(1))
    c = pf_core.optimal_proposal(np.ascontiguousarray(p), *args[:3],
                                 np.ascontiguousarray(b), args[4], np.random.default_rng(1))
    np.testing.assert_array_equal(a[0], c[0])
    np.testing.assert_allclose(a[1], c[1], rtol=1e-14)


def test_mean_cov_and_ess_of_weights_agree_with_the_log_weight_forms():
    rng = np.random.default_rng(7)
    particles = rng.normal(size=(300, 3))
    lw = pf_core.normalize_log_weights(rng.normal(size=300))
    for a, b in zip(pf_core.weighted_mean_cov(particles, lw),
                    pf_core.mean_cov(particles, np.exp(lw)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    assert pf_core.effective_sample_size_of_weights(np.exp(lw)) == \
        pytest.approx(pf_core.effective_sample_size(lw), rel=1e-13)


def test_small_linear_algebra_agrees_with_numpy():
    rng = np.random.default_rng(8)
    for scale in (1e-6, 1.0, 1e4):
        M = rng.normal(size=(3, 3))
        A = scale * (M @ M.T + 0.1 * np.eye(3))
        L = pf_core.cholesky(A)
        np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=1e-12, atol=0)
        np.testing.assert_allclose(pf_core.inv_lower(L), np.linalg.inv(L), rtol=1e-11)
        np.testing.assert_allclose(pf_core.inv_spd(A), np.linalg.inv(A), rtol=1e-9)
        J = pf_core._jittered(A + 1e-3 * scale * M)  # the 3 × 3 path against the general one
        S = 0.5 * ((A + 1e-3 * scale * M) + (A + 1e-3 * scale * M).T)
        np.testing.assert_array_equal(J, S + 1e-12 * max(1.0, np.trace(S)) * np.eye(3))
    for bad in (np.diag([1.0, -1.0, 1.0]), np.full((3, 3), np.nan)):
        with pytest.raises(np.linalg.LinAlgError):
            pf_core.cholesky(bad)
    A6 = np.eye(6) * 2.0  # other sizes go to np.linalg
    np.testing.assert_array_equal(pf_core.cholesky(A6), np.linalg.cholesky(A6))
