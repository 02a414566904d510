"""Batch and fixed-lag smoothers against the exact RTS smoother / Kalman filter, and edge cases."""

from dataclasses import replace

import numpy as np
import pytest
from reference import kalman_rts, make_synthetic

from hapticpose.estimation.fusion import FusionConfig, prepare_arrays, run_causal
from hapticpose.estimation.smoothers.batch import (
    BatchSmootherConfig,
    smooth_arrays,
)
from hapticpose.estimation.smoothers.fixed_lag import FixedLagConfig, FixedLagCore
from hapticpose.factors.error_process import BiasProcess
from hapticpose.factors.pose_factors import RobustConfig


def _cfg(fraction, kernel="none", constant=0.0, **kw):
    bias = BiasProcess(fraction=fraction, tau_s=10.0, constant_fraction=constant)
    return FusionConfig(bias=bias, robust=RobustConfig(kernel, 3.0), motion_scale=1.0,
                       measurement_scale=1.0, **kw)


def _arrays(syn, cfg):
    return prepare_arrays(syn.z, syn.R, syn.delta, syn.Q, syn.time, cfg)


def _constant_bias_case(T, seed, glance):
    """A synthetic episode with AR(1) and constant bias shares of 0.45, its fusion config, the
    glance (the true first pose, or None) and the exact Kalman / RTS references."""
    syn = make_synthetic(T, np.random.default_rng(seed), fraction=0.45, constant_fraction=0.45)
    cfg = _cfg(0.45, constant=0.45)
    g = syn.s[0] if glance else None
    return syn, cfg, g, kalman_rts(syn, glance=g, glance_cov=cfg.glance_cov)


@pytest.mark.parametrize("fraction", [0.0, 0.9])
def test_batch_smoother_matches_rts(fraction):
    syn = make_synthetic(300, np.random.default_rng(1), fraction=fraction)
    _, _, xs, Ps = kalman_rts(syn)
    cfg = _cfg(fraction)
    mean, cov = smooth_arrays(_arrays(syn, cfg), BatchSmootherConfig(fusion=cfg))
    sd = np.sqrt(np.diagonal(Ps, 0, 1, 2))
    assert np.abs((mean - xs) / sd).max() < 1e-3
    np.testing.assert_allclose(cov, Ps, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("glance", [False, True])
def test_constant_bias_component_matches_rts_and_kalman(glance):
    syn, cfg, g, (xf, Pf, xs, Ps) = _constant_bias_case(300, 7, glance)
    mean, cov = smooth_arrays(_arrays(syn, cfg), BatchSmootherConfig(fusion=cfg), g)
    assert np.abs((mean - xs) / np.sqrt(np.diagonal(Ps, 0, 1, 2))).max() < 1e-3
    np.testing.assert_allclose(cov, Ps, rtol=1e-4, atol=1e-9)
    core = FixedLagCore(FixedLagConfig(fusion=cfg))
    core.reset(g)
    fmean, fcov = run_causal(core, _arrays(syn, cfg))
    assert np.abs((fmean - xf) / np.sqrt(np.diagonal(Pf, 0, 1, 2))).max() < 1e-3
    np.testing.assert_allclose(fcov, Pf, rtol=1e-3, atol=1e-9)


def test_batch_smoother_with_glance_matches_rts():
    syn = make_synthetic(200, np.random.default_rng(2), fraction=0.9)
    cfg = _cfg(0.9)
    _, _, xs, Ps = kalman_rts(syn, glance=syn.s[0], glance_cov=cfg.glance_cov)
    mean, cov = smooth_arrays(_arrays(syn, cfg), BatchSmootherConfig(fusion=cfg), syn.s[0])
    assert np.abs(mean - xs).max() < 1e-3
    np.testing.assert_allclose(cov, Ps, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("lag_s", [FixedLagConfig().lag_s, 1.0])
def test_fixed_lag_matches_kalman_filter_over_a_long_run(lag_s):
    # 2,000 steps: many marginalisations (gtsam #1795/#2567 territory). The newest pose of a
    # linear-Gaussian graph does not depend on the lag, so the short default lag is exact too.
    syn = make_synthetic(2000, np.random.default_rng(3), fraction=0.9)
    xf, Pf, _, _ = kalman_rts(syn)
    cfg = _cfg(0.9)
    core = FixedLagCore(FixedLagConfig(fusion=cfg, lag_s=lag_s))
    mean, cov = run_causal(core, _arrays(syn, cfg))
    sd = np.sqrt(np.diagonal(Pf, 0, 1, 2))
    assert np.abs((mean - xf) / sd).max() < 1e-3
    np.testing.assert_allclose(cov, Pf, rtol=1e-3, atol=1e-9)


def test_theta_near_pi_wraps_in_both_smoothers():
    syn = make_synthetic(150, np.random.default_rng(4), fraction=0.9, theta0=np.pi - 0.02)
    cfg = _cfg(0.9)
    wrapped = syn.z.copy()
    wrapped[:, 2] = (wrapped[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert (np.abs(np.diff(wrapped[:, 2])) > np.pi).any()  # the data really crosses ±π
    unwrapped_syn = syn
    _, _, xs, _ = kalman_rts(unwrapped_syn)
    arrays = prepare_arrays(wrapped, syn.R, syn.delta, syn.Q, syn.time, cfg)
    mean, _ = smooth_arrays(arrays, BatchSmootherConfig(fusion=cfg))
    err = (mean[:, 2] - xs[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err).max() < 1e-3
    assert (mean[:, 2] >= -np.pi).all() and (mean[:, 2] < np.pi).all()
    fl, _ = run_causal(FixedLagCore(FixedLagConfig(fusion=cfg)), arrays)
    xf, _, _, _ = kalman_rts(unwrapped_syn)
    err = (fl[:, 2] - xf[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err).max() < 1e-3


def _corrupted(syn, jump=True):
    z = syn.z.copy()
    z[50] = np.nan                 # a NaN sample
    if jump:
        z[120] += [80.0, -80.0, 1.0]   # a jump the robust kernel must reject
    time = syn.time.copy()
    time[200:] += 3.0              # a 3 s gap in time
    return z, time


def _smooth(syn, kernel, jump):
    cfg = _cfg(0.9, kernel)
    z, time = _corrupted(syn, jump)
    return smooth_arrays(prepare_arrays(z, syn.R, syn.delta, syn.Q, time, cfg),
                         BatchSmootherConfig(fusion=cfg))


def test_nan_gap_and_jump_do_not_corrupt_the_smoother():
    syn = make_synthetic(300, np.random.default_rng(5), fraction=0.9)
    mean, cov = _smooth(syn, "huber", jump=True)
    assert np.isfinite(mean).all() and np.isfinite(cov).all()
    assert np.linalg.eigvalsh(cov).min() > 0
    # The NaN row and the gap leave the estimate close to the truth there.
    _, _, xs, Ps = kalman_rts(syn)
    assert np.abs(mean[:, :2] - syn.s[:, :2]).max() < 6 * np.sqrt(Ps[:, 0, 0].max())
    # The jump moves the robust estimate much less than a plain Gaussian one.
    base, _ = _smooth(syn, "huber", jump=False)
    robust_dev = np.abs(mean[110:131, :2] - base[110:131, :2]).max()
    plain, _ = _smooth(syn, "none", jump=True)
    plain_base, _ = _smooth(syn, "none", jump=False)
    plain_dev = np.abs(plain[110:131, :2] - plain_base[110:131, :2]).max()
    assert robust_dev < 0.3 * plain_dev


def test_nan_gap_and_jump_do_not_corrupt_the_fixed_lag_smoother():
    syn = make_synthetic(300, np.random.default_rng(5), fraction=0.9)
    z, time = _corrupted(syn)
    cfg = _cfg(0.9, "huber")
    mean, cov = run_causal(FixedLagCore(FixedLagConfig(fusion=cfg)),
                           prepare_arrays(z, syn.R, syn.delta, syn.Q, time, cfg))
    clean, _ = run_causal(FixedLagCore(FixedLagConfig(fusion=cfg)), _arrays(syn, cfg))
    assert np.isfinite(mean).all() and np.isfinite(cov).all()
    assert np.abs(mean[120, :2] - clean[120, :2]).max() < 3.0
    assert np.abs(mean[-1, :2] - syn.s[-1, :2]).max() < 15.0


def test_no_measurement_and_no_glance_gives_the_uninformed_prior():
    syn = make_synthetic(20, np.random.default_rng(6), fraction=0.9)
    cfg = _cfg(0.9)
    z = np.full_like(syn.z, np.nan)
    prior = (np.array([1.0, 2.0, 0.1]), np.diag([400.0, 400.0, 0.5]))
    mean, cov = smooth_arrays(prepare_arrays(z, syn.R, syn.delta, syn.Q, syn.time, cfg),
                              BatchSmootherConfig(fusion=cfg), prior=prior)
    np.testing.assert_allclose(mean[0], prior[0])
    np.testing.assert_allclose(mean[-1, :2], prior[0][:2] + syn.delta[:, :2].sum(0))
    assert np.all(np.diff(cov[:, 0, 0]) > 0) and cov[0, 0, 0] == 400.0


@pytest.mark.parametrize("glance", [False, True])
def test_lookahead_smoother_spans_the_filter_and_the_whole_episode_smoother(glance):
    """Look-ahead 0 is the Kalman filter, one longer than the episode the RTS smoother."""
    syn, cfg, g, (xf, Pf, xs, Ps) = _constant_bias_case(200, 8, glance)
    arrays = _arrays(syn, cfg)
    for lookahead_s, (ref_mean, ref_cov) in ((0.0, (xf, Pf)), (1e4, (xs, Ps))):
        mean, cov = smooth_arrays(arrays, BatchSmootherConfig(
            fusion=replace(cfg, lookahead_s=lookahead_s)), g)
        sd = np.sqrt(np.diagonal(ref_cov, 0, 1, 2))
        assert np.abs((mean - ref_mean) / sd).max() < 1e-3
        np.testing.assert_allclose(np.diagonal(cov, 0, 1, 2), np.diagonal(ref_cov, 0, 1, 2),
                                   rtol=1e-4)
    # a look-ahead in between: tighter than the filter, looser than the whole episode
    _, cov = smooth_arrays(arrays, BatchSmootherConfig(fusion=replace(cfg, lookahead_s=1.0)), g)
    var = np.diagonal(cov, 0, 1, 2)[:150]
    assert (var <= np.diagonal(Pf, 0, 1, 2)[:150] * (1 + 1e-9)).all()
    assert (var >= np.diagonal(Ps, 0, 1, 2)[:150] * (1 - 1e-9)).all()
    assert (var > np.diagonal(Ps, 0, 1, 2)[:150] * 1.001).any()


def test_lookahead_must_be_a_duration():
    from hapticpose.estimation.fusion import EstimatorConfigError

    with pytest.raises(EstimatorConfigError, match="lookahead_s"):
        FusionConfig(lookahead_s=-1.0)
    assert FusionConfig.from_dict(FusionConfig(lookahead_s=4.4).to_dict()).lookahead_s == 4.4
    assert "lookahead_s" not in FusionConfig().to_dict()


@pytest.mark.parametrize("T", [1, 2, 7, 300])
def test_lookahead_smoother_on_missing_rows_gaps_and_short_episodes(T):
    """NaN rows, a run of missing rows, a 3 s gap and episodes shorter than the look-ahead:
    finite, positive variances, the missing rows bridged (the look-ahead path)."""
    syn = make_synthetic(300, np.random.default_rng(9), fraction=0.5, constant_fraction=0.3)
    cfg = replace(_cfg(0.5, constant=0.3), lookahead_s=2.0)
    z, time = syn.z.copy(), syn.time.copy()
    z[0] = np.nan                      # no measurement at the start
    z[50:60] = np.nan                  # a run of gated rows
    time[200:] += 3.0                  # a time gap
    arrays = prepare_arrays(z[:T], syn.R[:T], syn.delta[:T - 1], syn.Q[:T - 1], time[:T], cfg)
    if not np.isfinite(arrays.z).all(axis=1).any():
        arrays = prepare_arrays(syn.z[:T], syn.R[:T], syn.delta[:T - 1], syn.Q[:T - 1],
                                time[:T], cfg)
    mean, cov = smooth_arrays(arrays, BatchSmootherConfig(fusion=cfg))
    assert mean.shape == (T, 3) and cov.shape == (T, 3, 3)
    assert np.isfinite(mean).all() and np.isfinite(cov).all()
    assert (np.linalg.eigvalsh(cov) > 0).all()
    assert (mean[:, 2] >= -np.pi).all() and (mean[:, 2] < np.pi).all()
    if T == 300:  # the missing run is bridged close to the truth
        sd = np.sqrt(cov[50:60, 0, 0])
        assert (np.abs(mean[50:60, 0] - syn.s[50:60, 0]) < 5 * sd).all()


def test_lookahead_smoother_wraps_theta_near_pi():
    syn = make_synthetic(150, np.random.default_rng(4), fraction=0.9, theta0=np.pi - 0.02)
    cfg = replace(_cfg(0.9), lookahead_s=1e4)          # the whole episode: the RTS smoother
    wrapped = syn.z.copy()
    wrapped[:, 2] = (wrapped[:, 2] + np.pi) % (2 * np.pi) - np.pi
    _, _, xs, _ = kalman_rts(syn)
    arrays = prepare_arrays(wrapped, syn.R, syn.delta, syn.Q, syn.time, cfg)
    for glance in (None, syn.s[0]):
        mean, _ = smooth_arrays(arrays, BatchSmootherConfig(fusion=cfg), glance)
        assert (mean[:, 2] >= -np.pi).all() and (mean[:, 2] < np.pi).all()
        if glance is None:
            err = (mean[:, 2] - xs[:, 2] + np.pi) % (2 * np.pi) - np.pi
            assert np.abs(err).max() < 1e-3
