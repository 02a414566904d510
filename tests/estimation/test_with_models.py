"""Estimators built from a (fake) ModelSet: registry, batch-causal vs online paths, glance, NaN."""

import numpy as np
import pytest
from conftest import episode_from_synthetic
from reference import kalman_rts

from hapticpose.estimation.base import Filter, Smoother
from hapticpose.estimation.fusion import EstimatorConfigError
from hapticpose.estimation.registry import make_estimator

OPTIONS = dict(bias_fraction=0.9, bias_tau_s=10.0, motion_scale=1.0, measurement_scale=1.0)


SCALED = dict(OPTIONS, residual_scale={"tau_s": [2.0, 4.0, 1.0], "intercept": [0.2, 0.1, 0.3],
                                       "slope": [0.5, 0.4, 0.8]})


@pytest.mark.parametrize("options", [OPTIONS, SCALED], ids=["plain", "residual-scale"])
@pytest.mark.parametrize("name", ["pf", "fixed-lag", "ukf"])
def test_batch_causal_estimate_equals_online_steps(name, options, synthetic, fake_models):
    ep = episode_from_synthetic(synthetic)
    a = make_estimator(name, fake_models, seed=3, **options)
    b = make_estimator(name, fake_models, seed=3, **options)
    assert isinstance(a, Filter) and a.causal
    batch = a.estimate(ep)
    online = b.estimate_online(ep)
    np.testing.assert_allclose(batch.mean, online.mean, atol=1e-6)
    np.testing.assert_allclose(batch.cov, online.cov, rtol=1e-5, atol=1e-9)


def test_smoother_from_models_matches_rts_and_glance_helps(synthetic, fake_models):
    ep = episode_from_synthetic(synthetic)
    sm = make_estimator("smoother", fake_models, **OPTIONS, robust_kernel="none")
    assert isinstance(sm, Smoother) and not sm.causal
    _, _, xs, Ps = kalman_rts(synthetic)
    traj = sm.estimate(ep)
    assert np.abs(traj.mean - xs).max() < 1e-3
    with_glance = sm.estimate(ep, glance=synthetic.s[0])
    err = np.sqrt(np.mean(np.sum((with_glance.mean - synthetic.s)[:, :2] ** 2, axis=1)))
    err0 = np.sqrt(np.mean(np.sum((traj.mean - synthetic.s)[:, :2] ** 2, axis=1)))
    assert err < err0
    assert np.trace(with_glance.cov[0]) < 0.1 * np.trace(traj.cov[0])


def test_online_step_survives_a_nan_sample_and_a_time_gap(synthetic, fake_models):
    ep = episode_from_synthetic(synthetic)
    for name in ("pf", "fixed-lag", "ukf"):
        f = make_estimator(name, fake_models, seed=0, **OPTIONS)
        f.reset(None)
        for t in range(60):
            x = np.array(ep.features[t])
            if t == 30:
                x[2] = np.nan
            mean, cov = f.step(x, None if t == 0 else ep.action[t - 1],
                               float(ep.time[t] + (2.0 if t > 40 else 0.0)))
            assert np.isfinite(mean).all() and np.isfinite(cov).all(), (name, t)
        assert np.abs(mean[:2] - synthetic.s[59, :2]).max() < 15.0


def test_unknown_option_is_a_clear_error(fake_models):
    with pytest.raises(EstimatorConfigError, match="unknown estimator option"):
        make_estimator("smoother", fake_models, nonsense=1)


@pytest.mark.parametrize("name", ["fixed-lag", "pf", "pf-modes"])
@pytest.mark.parametrize("calibration", [{"estimators": []},
                                         {"estimators": {"fixed-lag": 3, "pf": 3, "pf-modes": 3},
                                          "theta_hypotheses": {}}])
def test_a_calibration_of_the_wrong_shape_is_a_clear_error(fake_models, name, calibration):
    fake_models.calibration = calibration
    with pytest.raises(EstimatorConfigError, match="must be an object"):
        make_estimator(name, fake_models)


def test_smoother_on_an_episode_timed_in_microseconds(synthetic, fake_models):
    """A clock 10⁶ × too fast passes the loader (finite, increasing); each interval is then far
    longer than the bias τ, so φ = exp(−Δt/τ) underflows to 0: the bias forgets, no crash."""
    from dataclasses import replace

    ep = episode_from_synthetic(synthetic)
    ep_us = replace(ep, time=ep.time * 1e6)
    sm = make_estimator("smoother", fake_models, **OPTIONS)
    traj = sm.estimate(ep_us)
    assert np.isfinite(traj.mean).all() and np.isfinite(traj.cov).all()
    assert (np.linalg.eigvalsh(traj.cov) > 0).all()
