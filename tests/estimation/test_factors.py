"""Factors: noise models, robust kernels, the AR(1) bias link and the per-step graph."""

import gtsam
import numpy as np
import pytest

from hapticpose.factors.error_process import BiasProcess, ar1_link_covariances, gap_factors
from hapticpose.factors.noise import gaussian, robust, symmetric_pd
from hapticpose.factors.pose_factors import (
    RobustConfig,
    StepInputs,
    bias_key,
    bias_link,
    conditioned,
    measurement_factor,
    pose_key,
    step_factors,
)


def _values(**points):
    v = gtsam.Values()
    for key, p in points.items():
        kind, t = key[0], int(key[1:])
        v.insert(pose_key(t) if kind == "s" else bias_key(t), gtsam.Point3(*p))
    return v


def test_gaussian_noise_whitens_full_covariance():
    cov = np.array([[4.0, 1.0, 0.0], [1.0, 9.0, 0.2], [0.0, 0.2, 0.01]])
    R = gaussian(cov).R()
    np.testing.assert_allclose(R @ cov @ R.T, np.eye(3), atol=1e-10)


def test_near_singular_covariance_is_lifted_not_rejected():
    cov = np.diag([1.0, 1.0, 0.0])
    assert np.isfinite(gaussian(cov).R()).all()


def test_bias_link_error_and_jacobians_match_numerical_derivatives():
    rng = np.random.default_rng(0)
    phi = np.array([0.99, 0.98, 0.95])
    cov = np.diag([0.2, 0.3, 0.001])
    f = bias_link(3, phi, cov)
    a, b = rng.normal(size=3), rng.normal(size=3)
    vals = _values(c3=a, c4=b)
    r = b - phi * a
    assert f.error(vals) == pytest.approx(0.5 * r @ np.linalg.solve(cov, r), rel=1e-9)
    # Jacobians of the linearised factor vs central differences of the whitened error.
    jac = f.linearize(vals).jacobian()[0]
    W = gaussian(cov).R()

    def whitened(x):
        return W @ (x[3:] - phi * x[:3])

    x0 = np.concatenate([a, b])
    num = np.empty((3, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = 1e-6
        num[:, i] = (whitened(x0 + e) - whitened(x0 - e)) / 2e-6
    # Columns follow the factor's keys (c3, then c4).
    np.testing.assert_allclose(jac, num, atol=1e-6)


def test_measurement_factor_is_z_equals_pose_plus_bias():
    z = np.array([10.0, -5.0, 0.3])
    f = measurement_factor(0, z, np.eye(3), with_bias=True, robust_cfg=RobustConfig("none", 1))
    s, b = np.array([8.0, -4.0, 0.25]), np.array([2.0, -1.0, 0.05])  # z = s + b
    assert f.error(_values(s0=s, c0=-b)) == pytest.approx(0.0, abs=1e-12)
    assert f.error(_values(s0=s, c0=b)) > 1.0


def test_huber_downweights_a_large_residual():
    base = gaussian(np.eye(3))
    plain = gtsam.PriorFactorPoint3(pose_key(0), np.zeros(3), base)
    hub = gtsam.PriorFactorPoint3(pose_key(0), np.zeros(3), robust(base, "huber", 1.345))
    far = _values(s0=np.array([20.0, 0.0, 0.0]))
    assert hub.error(far) < 0.2 * plain.error(far)
    with pytest.raises(ValueError):
        robust(base, "nonsense", 1.0)


def test_ar1_link_keeps_a_stationary_marginal():
    B = np.tile(np.diag([4.0, 9.0, 0.01]), (50, 1, 1))
    phi = np.tile([0.99, 0.95, 0.9], (49, 1))
    link = ar1_link_covariances(B, phi)
    var = B[0]
    for t in range(49):
        var = np.diag(phi[t]) @ var @ np.diag(phi[t]) + link[t]
    np.testing.assert_allclose(var, B[0], rtol=1e-12)


def test_bias_process_validates_and_gives_per_axis_phi():
    bp = BiasProcess(fraction=0.9, tau_s=(10.0, 20.0, 5.0))
    np.testing.assert_allclose(bp.phi(0.1), np.exp(-0.1 / np.array([10.0, 20.0, 5.0])))
    assert bp.phi(np.array([0.1, 0.2])).shape == (2, 3)
    with pytest.raises(ValueError):
        BiasProcess(fraction=1.0)
    with pytest.raises(ValueError):
        BiasProcess(tau_s=-1.0)
    np.testing.assert_allclose(gap_factors(np.array([0.1, 0.5, 100.0]), 0.1, 50.0), [1, 5, 50])


def test_step_factors_skip_a_nan_measurement():
    inputs = StepInputs(z=np.array([np.nan, 0, 0]), white_cov=np.eye(3),
                        bias_prior_cov=np.eye(3))
    g = step_factors(0, inputs, RobustConfig())
    assert g.size() == 1  # only the bias prior


def test_symmetric_pd_on_a_stack_equals_one_matrix_at_a_time():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 3, 3))
    covs = a @ a.transpose(0, 2, 1)
    covs[2] = np.diag([1.0, 1.0, 0.0])            # singular: lifted
    covs[4, 0, 1] += 1e-9                          # slightly asymmetric: symmetrised
    stacked = symmetric_pd(covs)
    for i in range(5):
        np.testing.assert_array_equal(stacked[i], symmetric_pd(covs[i]))
    assert np.linalg.eigvalsh(stacked[2]).min() > 0
    np.testing.assert_array_equal(stacked[4], stacked[4].T)
    with pytest.raises(ValueError, match="non-finite"):
        symmetric_pd(np.where(np.eye(3) > 0, np.nan, 0.0)[None])


def test_conditioned_step_inputs_give_the_same_factors():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(3, 3, 3))
    W, Q, L = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    raw = StepInputs(z=np.array([1.0, 2.0, 0.1]), white_cov=W, delta=np.array([0.5, 0, 0]),
                     motion_cov=Q, bias_phi=np.array([0.9, 0.8, 0.7]), bias_link_cov=L)
    prepared = conditioned(raw)
    assert prepared.conditioned and conditioned(prepared) is prepared
    vals = _values(s2=rng.normal(size=3), s3=rng.normal(size=3), c2=rng.normal(size=3),
                   c3=rng.normal(size=3))
    g_raw, g_prepared = (step_factors(3, x, RobustConfig("none", 1)) for x in (raw, prepared))
    assert g_raw.size() == g_prepared.size() == 3
    assert g_prepared.error(vals) == pytest.approx(g_raw.error(vals), rel=1e-12)
