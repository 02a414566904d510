"""The residual scale: its recursion and its batch form agree, it leaves the mean alone, its fit
recovers a known scale law, and where the critic misses a change in the noise it makes the
covariance rank the error (a case whose answer is known)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from conftest import FakeModels, episode_from_synthetic  # noqa: E402
from reference import make_synthetic  # noqa: E402

from hapticpose.estimation.calibration import CalibrationConfig, fit_calibration  # noqa: E402
from hapticpose.estimation.calibration_scale import fit_log_scale  # noqa: E402
from hapticpose.estimation.fusion import EstimatorConfigError, FusionConfig  # noqa: E402
from hapticpose.estimation.metrics import (  # noqa: E402
    mean_log_likelihood,
    sigma_error_ranking,
)
from hapticpose.estimation.registry import make_estimator  # noqa: E402
from hapticpose.estimation.residual_scale import (  # noqa: E402
    ResidualScale,
    ResidualScaleState,
    discounted_sums,
    scaled_covariances,
)

SCALE = ResidualScale(tau_s=(2.0, 4.0, 1.0), intercept=(0.2, -0.1, 0.3), slope=(0.5, 0.3, 0.8))


def _rows(T: int, seed: int):
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 2.0, (T, 3))
    z[rng.random(T) < 0.15] = np.nan                      # missing / gated rows
    mean = rng.normal(0.0, 1.0, (T, 3))
    mean[:, 2] = (mean[:, 2] + np.pi) % (2 * np.pi) - np.pi
    A = rng.normal(size=(T, 3, 3))
    cov = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    R = np.repeat(np.diag([4.0, 4.0, 0.01])[None], T, axis=0)
    dt = rng.uniform(0.05, 0.3, T)
    return z, R, mean, cov, dt


def test_step_recursion_equals_the_batch_form():
    z, R, mean, cov, dt = _rows(200, 1)
    batch = scaled_covariances(SCALE, z, R, mean, cov, dt, two_sided=False)
    state = ResidualScaleState(SCALE)
    online = np.stack([state.step(z[t], R[t], mean[t], cov[t], dt[t]) for t in range(len(z))])
    np.testing.assert_allclose(online, batch, rtol=1e-12)
    state.reset()
    np.testing.assert_allclose(state.step(z[0], R[0], mean[0], cov[0], dt[0]), batch[0])


def test_discounted_sums_equal_the_direct_double_sum():
    rng = np.random.default_rng(2)
    T = 60
    values = rng.random((T, 2))
    values[rng.random((T, 2)) < 0.2] = np.nan
    dt = rng.uniform(0.1, 0.5, T)
    tau = np.array([0.7, 3.0])
    clock = np.cumsum(np.r_[0.0, dt[1:]])
    present = np.isfinite(values)
    for two_sided in (False, True):
        S, W = discounted_sums(values, np.exp(-dt[:, None] / tau), two_sided=two_sided)
        for t in range(T):
            s = np.arange(T) if two_sided else np.arange(t + 1)
            w = np.exp(-np.abs(clock[t] - clock[s])[:, None] / tau) * present[s]
            np.testing.assert_allclose(S[t], np.nansum(w * np.nan_to_num(values[s]), axis=0),
                                       rtol=1e-10)
            np.testing.assert_allclose(W[t], w.sum(axis=0), rtol=1e-10)


def test_scaled_covariances_stay_symmetric_positive_definite_and_none_is_identity():
    z, R, mean, cov, dt = _rows(100, 3)
    for two_sided in (False, True):
        out = scaled_covariances(SCALE, z, R, mean, cov, dt, two_sided=two_sided)
        assert np.isfinite(out).all()
        np.testing.assert_allclose(out, out.transpose(0, 2, 1))
        assert (np.linalg.eigvalsh(out) > 0).all()
    assert scaled_covariances(None, z, R, mean, cov, dt, two_sided=False) is cov
    # no evidence at all (every row missing): λ = e^c on every row
    flat = scaled_covariances(SCALE, np.full_like(z, np.nan), R, mean, cov, dt,
                              two_sided=True)
    d = np.exp(0.5 * np.asarray(SCALE.intercept))
    np.testing.assert_allclose(flat, cov * d[:, None] * d[None, :])


def test_fit_recovers_a_known_scale_law():
    rng = np.random.default_rng(4)
    f = rng.normal(-0.5, 0.8, 40000)
    ratio = np.exp(0.4 + 0.7 * f) * rng.standard_normal(f.size) ** 2   # e² / var
    (c, b), _ = fit_log_scale(f, ratio)
    assert abs(c - 0.4) < 0.05 and abs(b - 0.7) < 0.05
    # a law that would shrink the covariance as the residuals grow is held at a constant scale
    falling = np.exp(0.4 - 0.8 * f) * rng.standard_normal(f.size) ** 2
    (c, b), _ = fit_log_scale(f, falling)
    assert b == 0.0 and c == pytest.approx(np.log(np.mean(falling)))


def test_a_residual_law_without_held_out_gain_falls_back_to_a_constant():
    from hapticpose.estimation.calibration_scale import _cross_fit

    rng = np.random.default_rng(8)
    episode = np.repeat(np.arange(12), 1)
    valid = np.ones((12, 300), dtype=bool)
    f = rng.normal(-0.5, 0.8, (12, 300))
    noise = rng.standard_normal((12, 300)) ** 2
    assert _cross_fit(episode, valid, f, np.exp(0.2 + 0.8 * f) * noise)[0] > 0.05
    assert _cross_fit(episode, valid, f, np.exp(0.2) * noise)[0] < 0.0


def test_config_round_trip_and_bad_entries_are_one_line_errors():
    other = replace(SCALE, slope=(0.0, 0.0, 0.0))
    cfg = FusionConfig(residual_scale=SCALE, residual_scale_glance=other)
    back = FusionConfig.from_dict(cfg.to_dict())
    assert back == cfg and back.residual_scale == SCALE
    assert back.scale_for(False) == SCALE and back.scale_for(True) == other
    assert FusionConfig(residual_scale=SCALE).scale_for(True) == SCALE
    assert "residual_scale" not in FusionConfig().to_dict()
    for bad in ({"tau_s": [1, 1, 1], "intercept": [0, 0, 0]},
                {"tau_s": [0, 1, 1], "intercept": [0, 0, 0], "slope": [0, 0, 0]},
                {"tau_s": [1, 1, 1], "intercept": [0, float("nan"), 0], "slope": [0, 0, 0]}):
        d = cfg.to_dict()
        d["residual_scale"] = bad
        with pytest.raises(EstimatorConfigError, match="residual_scale"):
            FusionConfig.from_dict(d)


def _session_episodes(n: int, seed: int):
    """Episodes of which every other one has a three times larger observation error (a worse
    sensor session), which the critic's constant R does not report: only the residuals show it."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        syn = make_synthetic(160, rng, fraction=0.8, tau_s=2.0)
        gain = 3.0 if i % 2 else 1.0
        out.append(episode_from_synthetic(replace(syn, z=syn.s + (syn.z - syn.s) * gain)))
    return out, syn


def test_scale_makes_the_covariance_rank_an_error_the_critic_misses():
    train, syn = _session_episodes(14, 5)
    test, _ = _session_episodes(12, 6)
    models = FakeModels(syn.R[0], syn.Q[0])
    truth = np.concatenate([ep.pose for ep in test])
    scores = {}
    for with_scale in (False, True):
        models.calibration = fit_calibration(
            # a diffuse first pose: the offset each session keeps is what the law must see
            models, train, cfg=CalibrationConfig(seed=1, iterations=6, refit_iterations=2,
                                                 residual_scale=with_scale, start_prior=False))
        for name in ("smoother", "fixed-lag"):
            trajs = [make_estimator(name, models).estimate(ep) for ep in test]
            mean = np.concatenate([t.mean for t in trajs])
            cov = np.concatenate([t.cov for t in trajs])
            scores[name, with_scale] = (mean, mean_log_likelihood(mean, cov, truth),
                                        *sigma_error_ranking(mean, cov, truth))
    for name in ("smoother", "fixed-lag"):
        plain, scaled = scores[name, False], scores[name, True]
        np.testing.assert_allclose(scaled[0], plain[0])          # the mean is untouched
        assert scaled[1] > plain[1] + 0.1, (name, plain[1:], scaled[1:])
        assert scaled[2] > plain[2] + 0.05, (name, plain[1:], scaled[1:])


def test_within_episode_rmse_removes_each_episodes_constant_offset():
    from hapticpose.estimation.evaluation import within_episode_rmse_mm

    rng = np.random.default_rng(7)
    truths = [rng.normal(size=(50, 3)) for _ in range(3)]
    wiggle = [rng.normal(0.0, 1.0, (50, 3)) for _ in range(3)]
    means = [t + w + np.array([10.0 * k, -5.0, 0.0]) for k, (t, w) in
             enumerate(zip(truths, wiggle, strict=True))]
    expected = np.sqrt(np.mean(np.concatenate(
        [np.sum((w - w.mean(axis=0))[:, :2] ** 2, axis=1) for w in wiggle])))
    assert within_episode_rmse_mm(means, truths) == pytest.approx(expected, rel=1e-12)
    assert within_episode_rmse_mm(truths, truths) == 0.0


@pytest.mark.parametrize("name", ["smoother", "fixed-lag", "pf"])
def test_each_glance_mode_uses_its_own_law(name, synthetic, fake_models):
    ep = episode_from_synthetic(synthetic)
    flat = {"tau_s": [1.0, 1.0, 1.0], "slope": [0.0, 0.0, 0.0]}
    opts = dict(bias_fraction=0.9, bias_tau_s=10.0)
    plain = make_estimator(name, fake_models, seed=1, **opts)
    scaled = make_estimator(name, fake_models, seed=1, **opts,
                            residual_scale=dict(flat, intercept=[0.0, 0.0, 0.0]),
                            residual_scale_glance=dict(flat, intercept=[np.log(4.0)] * 3))
    np.testing.assert_allclose(scaled.estimate(ep).cov, plain.estimate(ep).cov, rtol=1e-9)
    g = synthetic.s[0]
    np.testing.assert_allclose(scaled.estimate(ep, glance=g).cov,
                               4.0 * plain.estimate(ep, glance=g).cov, rtol=1e-9)
    if name != "smoother":
        np.testing.assert_allclose(scaled.estimate_online(ep, glance=g).cov,
                                   4.0 * plain.estimate_online(ep, glance=g).cov, rtol=1e-6)


def test_episode_folds_keep_episodes_whole_with_two_or_more_per_fold():
    from hapticpose.estimation.calibration_scale import episode_folds

    episode = np.repeat([3, 0, 7, 1, 4, 9, 2, 8, 5, 6, 11, 10], 3)      # 12 episodes, 3 rows each
    fold = episode_folds(episode, 5)
    for e in np.unique(episode):
        assert np.unique(fold[episode == e]).size == 1                 # an episode is never split
    counts = [np.unique(episode[fold == f]).size for f in np.unique(fold)]
    assert len(counts) == 5 and min(counts) >= 2 and sum(counts) == 12
    np.testing.assert_array_equal(fold, episode_folds(episode, 5))     # deterministic
    # too few episodes for five folds of two: as many folds as pairs
    assert np.unique(episode_folds(np.arange(7), 5)).size == 3
    # two folds are the halves by parity of the episode index
    np.testing.assert_array_equal(episode_folds(np.arange(10), 2), np.arange(10) % 2)


def test_the_cross_fit_uses_the_folds_it_is_given():
    from hapticpose.estimation.calibration_scale import _cross_fit

    rng = np.random.default_rng(3)
    episode = np.arange(12)
    valid = np.ones((12, 200), dtype=bool)
    f = rng.normal(-0.5, 0.8, (12, 200))
    # one episode with ten times the error of the others: how much a fit without it
    # understates it depends on how many episodes that fit had
    scale = np.where(episode[:, None] == 5, 10.0, 1.0)
    ratio = scale * rng.standard_normal((12, 200)) ** 2
    halves, fifths = (_cross_fit(episode, valid, f, ratio, 2),
                      _cross_fit(episode, valid, f, ratio, 5))
    assert halves[1][False] != pytest.approx(fifths[1][False])
    assert halves[1][False] > 1.0 and fifths[1][False] > 1.0


def test_calibration_config_rejects_bad_fold_counts():
    from hapticpose.estimation.calibration import CalibrationConfig
    from hapticpose.estimation.calibration_surrogate import CalibrationError

    assert CalibrationConfig().crossfit_folds == 5
    for bad in (1, 0, True, 2.0, "5"):
        with pytest.raises(CalibrationError, match="crossfit_folds"):
            CalibrationConfig(crossfit_folds=bad)


def test_pooled_inflation_is_the_ratio_of_sums_with_the_ratio_estimators_error():
    from hapticpose.estimation.calibration_scale import pooled_inflation_bound

    expected = np.array([100.0, 200.0, 300.0, 400.0])
    # observed in proportion to expected: the ratio, with no spread to add
    assert pooled_inflation_bound(1.5 * expected, expected) == pytest.approx(1.5)
    observed = np.array([150.0, 260.0, 390.0, 560.0])
    ratio = observed.sum() / expected.sum()
    se = np.sqrt(np.sum((observed - ratio * expected) ** 2) / expected.sum() ** 2 * 4 / 3)
    assert pooled_inflation_bound(observed, expected) == pytest.approx(ratio + se)
    assert pooled_inflation_bound(0.5 * expected, expected) == 1.0       # never below 1
    with pytest.raises(ValueError, match="pooled_inflation_bound"):
        pooled_inflation_bound(observed[:1], expected[:1])


def test_pooling_agrees_on_like_episodes_and_not_when_one_dominates():
    from hapticpose.estimation.calibration_scale import _cross_fit

    rng = np.random.default_rng(4)
    episode = np.arange(20)
    valid = np.ones((20, 200), dtype=bool)
    f = rng.normal(-0.5, 0.8, (20, 200))
    noise = rng.standard_normal((20, 200)) ** 2
    alike = [_cross_fit(episode, valid, f, 2.0 * noise, 5, p)[1][False]
             for p in ("episodes", "pooled")]
    assert alike[0] == pytest.approx(alike[1], rel=0.05)
    # one episode with 200 times the others' error: a fit without it is far narrower, and the
    # mean of per-episode ratios is driven by that one fold; the pooled ratio is not
    heavy = np.where(episode[:, None] == 7, 200.0, 1.0) * noise
    by_episode, pooled = (_cross_fit(episode, valid, f, heavy, 5, p)[1][False]
                          for p in ("episodes", "pooled"))
    assert by_episode > 3.0 * pooled
    assert pooled >= 1.0


def test_calibration_config_rejects_an_unknown_pooling():
    from hapticpose.estimation.calibration import CalibrationConfig
    from hapticpose.estimation.calibration_surrogate import CalibrationError

    for bad in ("mean", 1, None):
        with pytest.raises(CalibrationError, match="crossfit_pooling"):
            CalibrationConfig(crossfit_pooling=bad)
    from hapticpose.estimation.calibration_scale import fit_residual_scale

    with pytest.raises(ValueError, match="pooling"):       # checked before the rows are read
        fit_residual_scale(None, None, smooth=False, pooling="mean")


SPREAD_SCALE = replace(SCALE, spread_slope=(0.0, 1.5, 0.7), spread_tau_s=(3.0, 8.0, 2.0),
                       spread_ref_mm=1.3)


def test_spread_term_step_recursion_equals_the_batch_form():
    """With the members' spread the online recursion still gives the batch factors; the spread
    of a row without a measurement is not read; a law that reads it refuses to run without."""
    z, R, mean, cov, dt = _rows(200, 2)
    spread = np.random.default_rng(3).uniform(0.5, 4.0, len(z))
    batch = scaled_covariances(SPREAD_SCALE, z, R, mean, cov, dt, two_sided=False,
                               spread=spread)
    state = ResidualScaleState(SPREAD_SCALE)
    online = np.stack([state.step(z[t], R[t], mean[t], cov[t], dt[t],
                                  spread[t] if np.isfinite(z[t]).all() else None)
                       for t in range(len(z))])
    np.testing.assert_allclose(online, batch, rtol=1e-12)
    assert not np.allclose(batch, scaled_covariances(SCALE, z, R, mean, cov, dt,
                                                     two_sided=False))
    missing = ~np.isfinite(z).all(axis=1)
    other = spread.copy()
    other[missing] = 99.0
    np.testing.assert_array_equal(batch, scaled_covariances(
        SPREAD_SCALE, z, R, mean, cov, dt, two_sided=False, spread=other))
    with pytest.raises(ValueError, match="spread"):
        scaled_covariances(SPREAD_SCALE, z, R, mean, cov, dt, two_sided=False)
    with pytest.raises(ValueError, match="spread"):
        ResidualScaleState(SPREAD_SCALE).step(np.zeros(3), R[0], mean[0], cov[0], 0.1)


def test_spread_term_round_trip_and_older_entries():
    d = SPREAD_SCALE.to_dict()
    assert set(d) == {"tau_s", "intercept", "slope", "spread_slope", "spread_tau_s",
                      "spread_ref_mm"}
    assert ResidualScale.from_dict(d) == SPREAD_SCALE and SPREAD_SCALE.uses_spread
    # a law without the term writes (and reads) the keys it always had
    assert set(SCALE.to_dict()) == {"tau_s", "intercept", "slope"}
    assert not ResidualScale.from_dict(SCALE.to_dict()).uses_spread
    for bad in ({**d, "spread_slope": [0.0, -1.0, 0.0]}, {**d, "spread_ref_mm": 0.0},
                {**d, "spread_tau_s": [1.0, 0.0, 1.0]},
                {k: v for k, v in d.items() if k != "spread_ref_mm"}):
        with pytest.raises(ValueError, match="residual_scale"):
            ResidualScale.from_dict(bad)


def test_spread_term_is_kept_where_the_error_follows_the_members_spread():
    """Episodes whose error grows with a spread the critic does not see: the fit keeps the term
    with a slope near 2 (error σ ∝ spread) and a held-out gain; where the error does not follow
    the spread it is left out."""
    from hapticpose.estimation.calibration_scale import _fit_spread
    from hapticpose.estimation.residual_scale import spread_feature

    rng = np.random.default_rng(11)
    E, T = 16, 300
    episode = np.arange(E)
    valid = np.ones((E, T), dtype=bool)
    spread = np.repeat(rng.uniform(0.5, 3.0, E)[:, None], T, axis=1) \
        * rng.uniform(0.9, 1.1, (E, T))
    dt = np.full((E, T), 0.1)
    features = {}
    for tau in (1.0, 8.0):
        S, W = discounted_sums(spread.T, np.exp(-dt / tau).T, two_sided=False)
        features[tau] = spread_feature(S, W, 1.0).T
    noise = rng.standard_normal((E, T)) ** 2
    tau, (c, b), inflation, report = _fit_spread(episode, valid, spread ** 2 * noise, features,
                                                 5, "episodes")
    assert report["kept"] and report["held_out_gain_per_step"] > 0.05
    assert 1.6 < b <= 2.0 and inflation >= 1.0
    unrelated = np.exp(0.3) * noise
    assert _fit_spread(episode, valid, unrelated, features, 5, "episodes")[0] is None


def test_spread_term_is_offered_only_where_every_fold_holds_two_episodes():
    """With fewer episodes than two per cross-fit fold a second regressor's held-out gain is
    the noise of a few episodes: the term is not offered (the law is the residuals' alone)."""
    from hapticpose.estimation.calibration_scale import fit_residual_scale
    from hapticpose.estimation.calibration_surrogate import stacked_arrays

    rng = np.random.default_rng(12)
    episodes = [episode_from_synthetic(make_synthetic(120, rng, fraction=0.8, tau_s=2.0))
                for _ in range(10)]
    syn = make_synthetic(120, rng, fraction=0.8, tau_s=2.0)
    models = FakeModels(syn.R[0], syn.Q[0])
    params = np.tile([1.0, 1.0, 0.5, 0.1, 5.0], (3, 1))
    for n, offered in ((6, False), (10, True)):
        arrays = stacked_arrays(models, episodes[:n], (False,), (1.0, 1.0, 0.01))
        arrays = replace(arrays, spread=np.where(arrays.valid,
                                                 rng.uniform(0.5, 3.0, arrays.z.shape), np.nan))
        _, report = fit_residual_scale(arrays, params, smooth=False)
        assert (report["member_spread"] is not None) == offered, n
