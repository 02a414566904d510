"""Gating of bad samples: the pure rule (batch = online), the envelope, and every estimator fed
random glitches (values, positions, lengths, NaN, times, actions) must stay finite, PSD, bounded."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FakeModels, episode_from_synthetic
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import make_synthetic

from hapticpose.data.episode import Episode
from hapticpose.estimation.envelope import Envelope, EnvelopeError, fit_envelope
from hapticpose.estimation.gating import (
    GateConfig,
    OnlineGate,
    affected,
    gate_episode,
    gate_rows,
    motion_bridges,
    sanitized,
)
from hapticpose.estimation.registry import make_estimator

OPTIONS = dict(bias_fraction=0.9, bias_tau_s=10.0, motion_scale=1.0, measurement_scale=1.0)
ESTIMATORS = ["observation", "pf", "fixed-lag", "smoother", "ukf"]
ONLINE = ["observation", "pf", "fixed-lag", "ukf"]
T = 80


def _options(name):
    if name == "observation":
        return {}
    return dict(OPTIONS, **({"n_particles": 200} if name == "pf" else {}))


class EnvelopeModels(FakeModels):
    """`FakeModels` with a training envelope fitted on clean synthetic episodes."""

    def __init__(self, R, Q, envelope):
        super().__init__(R, Q)
        self.envelope = envelope


@pytest.fixture(scope="module")
def training():
    return [episode_from_synthetic(make_synthetic(300, np.random.default_rng(s), fraction=0.9))
            for s in (11, 12, 13)]


@pytest.fixture(scope="module")
def env_models(training):
    syn = make_synthetic(300, np.random.default_rng(11), fraction=0.9)
    return EnvelopeModels(syn.R[0], syn.Q[0], fit_envelope(training))


@pytest.fixture(scope="module")
def clean():
    syn = make_synthetic(T, np.random.default_rng(21), fraction=0.9)
    return episode_from_synthetic(syn)


# --- the pure rule -----------------------------------------------------------------------------
def test_envelope_round_trip_and_clear_errors(training):
    env = fit_envelope(training)
    parsed = Envelope.from_dict(env)
    assert parsed.to_dict() == env
    assert (parsed.low < parsed.high).all() and (parsed.step > 0).all()
    for key, value in (("low", [0.0] * 5), ("step", [0.0] * 6), ("dt_s", float("nan"))):
        with pytest.raises(EnvelopeError, match=key):
            Envelope.from_dict({**env, key: value})
    with pytest.raises(EnvelopeError, match="low >= high"):
        Envelope.from_dict({**env, "high": env["low"]})
    with pytest.raises(EnvelopeError, match="format"):
        Envelope.from_dict({"low": 1})
    with pytest.raises(EnvelopeError, match="'info' must be an object"):
        Envelope.from_dict({**env, "info": 5})


def test_clean_training_data_is_not_gated(training):
    env = Envelope.from_dict(fit_envelope(training))
    rows = sum(len(ep) for ep in training)
    gated = sum(int(gate_rows(ep.features, ep.action, ep.time, env).sum()) for ep in training)
    assert gated <= 0.005 * rows


def test_each_kind_of_bad_sample_is_gated(training, clean):
    env = Envelope.from_dict(fit_envelope(training))
    f, a = np.array(clean.features), np.array(clean.action)
    f[10, 0] = np.nan                              # non-finite
    f[20, 1] = env.high[1] + 1.0                   # outside the envelope
    f[30, 2] += 20 * env.step[2]                   # one-row glitch inside the range...
    f[30, 2] = np.clip(f[30, 2], env.low[2], env.high[2] - 1e-9)
    f[40:43, 3] = f[39, 3] + 30 * env.step[3]      # a burst of three rows
    f[40:43, 3] = np.minimum(f[40:43, 3], env.high[3] - 1e-9)
    a[49] = 1e6                                    # absurd action into row 50
    res = gate_episode(f, a, clean.time, env)
    assert res.row_bad[[10, 20, 40, 41, 42]].all() and res.reasons[10] == "non-finite"
    assert res.reasons[20] == "range" and res.reasons[40] == "jump"
    assert res.action_bad[50] and not res.row_bad[50]
    if abs(f[30, 2] - f[29, 2]) > env.step[2]:
        assert res.row_bad[30]
    expected = {10, 20, 30, 40, 41, 42, 50}
    assert set(np.flatnonzero(res.gated)) <= expected
    assert set(np.flatnonzero(res.gated)) >= expected - {30}


def test_a_persistent_change_is_accepted_after_the_longest_burst(training, clean):
    env = Envelope.from_dict(fit_envelope(training))
    f = np.array(clean.features)
    f[40:, 3] += 0.5 * (env.high[3] - env.low[3])  # a real level change, not a glitch
    f[:, 3] = np.clip(f[:, 3], env.low[3], env.high[3] - 1e-9)
    res = gate_episode(f, clean.action, clean.time, env, GateConfig(max_burst=4))
    assert res.row_bad[40:44].all() and not res.row_bad[44:].any()


def test_without_an_envelope_only_nonfinite_and_time_faults_are_gated(clean):
    f = np.array(clean.features)
    f[5] *= 100.0
    f[7, 2] = np.inf
    gate = OnlineGate(None)
    flags = []
    for t in range(12):
        time_s = np.nan if t == 9 else (clean.time[8] if t == 10 else clean.time[t])
        flags.append(gate.step(f[t], None if t == 0 else clean.action[t - 1], time_s).gated)
    assert np.flatnonzero(flags).tolist() == [7, 9, 10]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 6), max_burst=st.integers(1, 6))
def test_batch_gate_equals_online_gate_on_random_streams(training, seed, n, max_burst):
    rng = np.random.default_rng(seed)
    env = Envelope.from_dict(fit_envelope(training))
    ep = training[seed % 3]
    f, a = np.array(ep.features[:120]), np.array(ep.action[:120])
    time_s = np.array(ep.time[:120])
    for _ in range(n):
        t, c, k = rng.integers(0, 120), rng.integers(0, 6), rng.integers(1, 5)
        f[t:t + k, c] = rng.choice([np.nan, np.inf, 1e6, f[t, c] + rng.normal(0, 5) *
                                    env.step[c]])
        a[rng.integers(0, 120)] = rng.choice([1e6, -1e3, 0.0])
        time_s[rng.integers(1, 120)] = rng.choice([np.nan, time_s[0] - 1.0, time_s[0]])
    cfg = GateConfig(max_burst=max_burst)
    batch = gate_episode(f, a, time_s, env, cfg)
    gate = OnlineGate(env, cfg)
    online = [gate.step(f[t], None if t == 0 else a[t - 1], time_s[t]) for t in range(120)]
    np.testing.assert_array_equal(batch.row_bad, [v.row_bad for v in online])
    np.testing.assert_array_equal(batch.action_bad, [v.action_bad for v in online])


def test_affected_windows_and_motion_bridges():
    bad = np.zeros(12, dtype=bool)
    bad[[4, 7, 8]] = True
    act = np.zeros(12, dtype=bool)
    act[10] = True
    assert np.flatnonzero(affected(bad, window=5)).tolist() == list(range(4, 12))
    b = motion_bridges(bad, act)
    assert b.usable.tolist() == [0, 1, 2, 3, 5, 6, 9, 10, 11]
    # the bridge into row 10 spans its bad action; the steps into gated rows 4, 7, 8 have none
    assert b.span_ok.tolist() == [True, True, True, True, True, True, False, True]
    assert np.flatnonzero(b.missing).tolist() == [3, 6, 7, 9]
    d = np.arange(33.0).reshape(11, 3)
    summed, _ = b.summed(d, d)
    np.testing.assert_array_equal(summed[4], d[3] + d[4])  # into row 5, from row 3
    np.testing.assert_array_equal(summed[8], d[6] + d[7] + d[8])  # into row 9, from row 6
    np.testing.assert_array_equal(summed[[0, 1, 2, 5, 9, 10]], d[[0, 1, 2, 5, 9, 10]])
    f = np.arange(12.0)[:, None] * np.ones((1, 6))
    f[7:9] = 1e6
    fb = b.features(sanitized(f, bad))
    np.testing.assert_allclose(fb[:, 0], np.arange(12.0))  # a straight line is interpolated
    f = np.arange(12.0)[:, None] * np.ones((1, 6))
    f[4] = np.nan
    s = sanitized(f, bad)
    assert np.isfinite(s).all() and s[4, 0] == 3.0


# --- every estimator, random glitches ----------------------------------------------------------
glitch = st.tuples(st.integers(0, T - 1), st.integers(1, 4), st.integers(-1, 5),
                   st.sampled_from(["nan", "inf", "-inf", "huge", "x100", "65535", "inrange"]),
                   st.floats(0.0, 1.0))


def _apply(f: np.ndarray, g, env: Envelope) -> None:
    t, k, c, kind, u = g
    cols = list(range(6)) if c < 0 else [c]
    rows = slice(t, t + k)
    for col in cols:
        if kind == "nan":
            f[rows, col] = np.nan
        elif kind == "inf":
            f[rows, col] = np.inf
        elif kind == "-inf":
            f[rows, col] = -np.inf
        elif kind == "huge":
            f[rows, col] = 1e12
        elif kind == "x100":
            f[rows, col] *= 100.0
        elif kind == "65535":
            f[rows, col] = 65535.0
        else:
            f[rows, col] = env.low[col] + u * (env.high[col] - env.low[col])


def _check(mean, cov, truth, label):
    assert np.isfinite(mean).all() and np.isfinite(cov).all(), label
    eig = np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    assert eig.min() > 0, (label, eig.min())
    assert eig.max() < 1e8, (label, eig.max())
    assert np.abs(mean[..., :2] - truth[..., :2]).max() < 2000.0, label


@pytest.mark.parametrize("name", ESTIMATORS)
@settings(max_examples=8, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(glitches=st.lists(glitch, min_size=1, max_size=5),
       actions=st.lists(st.tuples(st.integers(0, T - 1), st.sampled_from([1e6, -1e6, 1e300])),
                        max_size=2))
def test_every_estimator_batch_survives_random_glitches(name, env_models, clean, glitches,
                                                        actions):
    env = Envelope.from_dict(env_models.envelope)
    f, a = np.array(clean.features), np.array(clean.action)
    for g in glitches:
        _apply(f, g, env)
    for t, v in actions:
        a[t] = v
    ep = Episode(name="glitched", object="synthetic", time=clean.time, features=f, action=a,
                 pose=clean.pose)
    traj = make_estimator(name, env_models, seed=0, **_options(name)).estimate(ep)
    _check(traj.mean, traj.cov, clean.pose, name)
    assert traj.gated[~np.isfinite(f).all(axis=1)].all()


@settings(max_examples=8, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(glitches=st.lists(glitch, min_size=1, max_size=5))
def test_the_lookahead_smoother_survives_random_glitches(env_models, clean, glitches):
    """The smoother with a look-ahead (the calibration's exact per-axis path), same glitches."""
    env = Envelope.from_dict(env_models.envelope)
    f = np.array(clean.features)
    for g in glitches:
        _apply(f, g, env)
    ep = Episode(name="glitched", object="synthetic", time=clean.time, features=f,
                 action=clean.action, pose=clean.pose)
    traj = make_estimator("smoother", env_models, seed=0, lookahead_s=1.0,
                          **_options("smoother")).estimate(ep)
    _check(traj.mean, traj.cov, clean.pose, "smoother, look-ahead")
    assert traj.gated[~np.isfinite(f).all(axis=1)].all()


@pytest.mark.parametrize("name", ONLINE)
@settings(max_examples=6, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(glitches=st.lists(glitch, max_size=4),
       times=st.lists(st.tuples(st.integers(1, T - 1), st.sampled_from(["nan", "repeat", "back",
                                                                        "inf"])), max_size=3),
       actions=st.lists(st.tuples(st.integers(1, T - 1), st.sampled_from([1e6, np.nan, np.inf])),
                        max_size=2))
def test_every_online_estimator_survives_random_glitches_and_bad_times(name, env_models, clean,
                                                                       glitches, times, actions):
    env = Envelope.from_dict(env_models.envelope)
    f, a = np.array(clean.features), np.array(clean.action)
    time_s = np.array(clean.time)
    for g in glitches:
        _apply(f, g, env)
    for t, kind in times:
        time_s[t] = {"nan": np.nan, "repeat": time_s[t - 1], "back": time_s[t - 1] - 0.5,
                     "inf": np.inf}[kind]
    for t, v in actions:
        a[t - 1] = v
    est = make_estimator(name, env_models, seed=0, **_options(name))
    est.reset(None)
    for t in range(T):
        mean, cov = est.step(f[t], None if t == 0 else a[t - 1], float(time_s[t]))
        _check(mean, cov, clean.pose[t], (name, t))


@pytest.mark.parametrize("name", ["pf", "fixed-lag", "ukf"])
def test_batch_and_online_agree_on_a_glitched_episode(name, env_models, clean):
    env = Envelope.from_dict(env_models.envelope)
    f, a = np.array(clean.features), np.array(clean.action)
    for g in ((12, 1, 0, "huge", 0.0), (30, 3, -1, "nan", 0.0), (50, 1, 4, "inrange", 0.9)):
        _apply(f, g, env)
    a[60] = a[31] = 1e6  # a bad action alone, and one inside the three-row burst
    ep = Episode(name="glitched", object="synthetic", time=clean.time, features=f, action=a,
                 pose=clean.pose)
    batch = make_estimator(name, env_models, seed=3, **_options(name)).estimate(ep)
    online = make_estimator(name, env_models, seed=3, **_options(name)).estimate_online(ep)
    np.testing.assert_array_equal(batch.gated, online.gated)
    assert batch.gated[[12, 30, 31, 32, 61]].all()
    np.testing.assert_allclose(batch.mean, online.mean, atol=1e-6)
    np.testing.assert_allclose(batch.cov, online.cov, rtol=1e-5, atol=1e-9)


# --- the Python API cases of the issue ---------------------------------------------------------
@pytest.mark.parametrize("name", ESTIMATORS)
def test_features_x100_are_all_gated_and_the_covariance_says_so(name, env_models, clean):
    ep = Episode(name="x100", object="synthetic", time=clean.time,
                 features=np.array(clean.features) * 100.0, action=clean.action,
                 pose=clean.pose)
    traj = make_estimator(name, env_models, seed=0, **_options(name)).estimate(ep)
    assert traj.gated.all()
    _check(traj.mean, traj.cov, clean.pose, name)
    sigma = np.sqrt(traj.cov[:, 0, 0] + traj.cov[:, 1, 1])
    err = np.linalg.norm(traj.mean[:, :2] - clean.pose[:, :2], axis=1)
    assert (err < 5.0 * sigma).all()                  # no large error with a small σ
    assert np.all(np.diff(np.trace(traj.cov, axis1=1, axis2=2)) >= -1e-6)


@pytest.mark.parametrize("name", ONLINE)
def test_nan_time_and_huge_action_online_do_not_crash(name, env_models, fake_models, clean):
    for models in (env_models, fake_models):             # with and without an envelope
        est = make_estimator(name, models, seed=0, **_options(name))
        est.reset(None)
        for t in range(40):
            time_s = np.nan if t == 15 else float(clean.time[t])
            act = None if t == 0 else (np.array([1e6, 1e6]) if t == 25 else clean.action[t - 1])
            mean, cov = est.step(clean.features[t], act, time_s)
            _check(mean, cov, clean.pose[t], (name, t))
            if t in (15, 25) and models is env_models:
                assert est.last_gated
