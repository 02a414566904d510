"""``gamma_mode="stream"``: the controllers carry the stream Γ along the reach, and a rollout's
poses are the stream Γ read over the reach's rows and then the predicted ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticpose.control.modelset_rollout import ModelSetRolloutModel
from hapticpose.control.mpc import MPCConfig, RandomShootingMPC
from hapticpose.control.mpc_cov import CovarianceAwareMPC, MPCCovConfig
from hapticpose.control.reach import check_stream_gamma, resolve_gamma_mode
from hapticpose.control.rollout import rollout
from hapticpose.control.runner import ReachError
from hapticpose.drivers.base import Hand
from hapticpose.estimation.observation.windows import ModelInputError
from hapticpose.estimation.training import TrainConfig, train
from tests.models.synth import synthetic_episodes


@pytest.fixture(scope="module")
def stream_set(tmp_path_factory):
    torch.set_num_threads(1)
    eps = synthetic_episodes(n=30, rows=50, seed=3)
    models, _ = train(TrainConfig(out=str(tmp_path_factory.mktemp("s") / "set"), features=7,
                                  observation="mlp", epochs=3, stream_gamma=True,
                                  calibrate=False, progress=False), episodes=eps)
    return models, eps


def test_rollout_is_the_stream_read_over_the_reach_then_the_prediction(stream_set):
    models, eps = stream_set
    model = ModelSetRolloutModel(models, bf16=False)
    ctrl = CovarianceAwareMPC(model, MPCCovConfig(samples=16, horizon=4, gamma_mode="stream"),
                              Hand.action_low, Hand.action_high)
    f = eps[-1].features
    ctrl.reset(np.array([0.0, 130.0]))
    for t in range(6):
        ctrl.act(f[t], np.array([0.0, 130.0, 0.0]), np.eye(3))
    stream = models.stream_observation
    np.testing.assert_allclose(model.stream_pose(), stream.predict(f[:6])[-1], atol=1e-4)
    actions = ctrl.sample()
    res = rollout(model, ctrl.buffer.tensor(), actions, stream_gamma=True)
    for k in (0, 5, 15):
        rows = np.concatenate([f[:6], res.features[k].numpy().astype(np.float64)])
        np.testing.assert_allclose(res.pose[k].numpy(), stream.predict(rows)[6:], atol=1e-3)
    # the belief shift uses the stream Γ's pose now
    shift = ctrl.position_shift(ctrl.buffer.tensor(), np.array([1.0, 131.0, 0.0]), True)
    np.testing.assert_allclose(shift.numpy(), [1.0, 131.0] - model.stream_pose()[:2], atol=1e-4)
    # a new reach starts the stream again from its first row
    ctrl.reset(np.array([0.0, 130.0]))
    ctrl.act(f[10], np.array([0.0, 130.0, 0.0]), np.eye(3))
    np.testing.assert_allclose(model.stream_pose(), stream.predict(f[10:11])[-1], atol=1e-4)


def test_random_shooting_runs_on_the_stream_too(stream_set):
    models, eps = stream_set
    ctrl = RandomShootingMPC(ModelSetRolloutModel(models, bf16=False),
                             MPCConfig(samples=8, horizon=3, w1=0.8, w2=0.2,
                                       gamma_mode="stream"), Hand.action_low, Hand.action_high)
    ctrl.reset(np.array([0.0, 130.0]))
    a = ctrl.act(eps[0].features[0], np.array([0.0, 130.0, 0.0]), np.eye(3))
    assert a.shape == (2,) and np.isfinite(a).all()


def test_a_set_without_a_stream_gamma_is_a_clear_error(stream_set):
    models, eps = stream_set
    stream, models.stream_observation = models.stream_observation, None
    try:
        with pytest.raises(ReachError, match="no stream Γ"):
            check_stream_gamma("stream", models, "DIR")
        check_stream_gamma("exact", models, "DIR")
        ctrl = CovarianceAwareMPC(ModelSetRolloutModel(models, bf16=False),
                                  MPCCovConfig(samples=8, horizon=3, gamma_mode="stream"),
                                  Hand.action_low, Hand.action_high)
        ctrl.reset(np.array([0.0, 130.0]))
        with pytest.raises(ModelInputError, match="--stream-gamma"):
            ctrl.act(eps[0].features[0], np.array([0.0, 130.0, 0.0]), np.eye(3))
    finally:
        models.stream_observation = stream


def test_auto_gamma_is_the_stream_where_the_set_has_one(stream_set):
    models, _ = stream_set
    assert resolve_gamma_mode("auto", models, "DIR") == "stream"
    assert resolve_gamma_mode("linear", models, "DIR") == "linear"
    stream, models.stream_observation = models.stream_observation, None
    try:
        assert resolve_gamma_mode("auto", models, "DIR") == "exact"
        with pytest.raises(ReachError, match="no stream Γ"):
            resolve_gamma_mode("stream", models, "DIR")
        with pytest.raises(ReachError, match="--gamma must be one of"):
            resolve_gamma_mode("fast", models, "DIR")
    finally:
        models.stream_observation = stream


@pytest.mark.parametrize("glitch", ["nan", "q1", "loads"])
def test_a_glitch_row_never_reaches_the_models(stream_set, glitch):
    """The estimators' gate decides; a gated row is replaced by the last accepted one, so the
    stream Γ's state and the rollout buffer are those of the clean rows."""
    models, eps = stream_set
    f = eps[-2].features[:12].copy()
    bad = f.copy()
    if glitch == "nan":
        bad[6, 2] = np.nan
    elif glitch == "q1":
        bad[6, 0] = 10.0                         # a garbage servo read
    else:
        bad[6, 2:4] = 30000.0
    runs = {}
    for name, rows in (("clean", np.concatenate([f[:6], f[5:6], f[7:]])), ("bad", bad)):
        model = ModelSetRolloutModel(models, bf16=False)
        ctrl = CovarianceAwareMPC(model, MPCCovConfig(samples=8, horizon=3,
                                                      gamma_mode="stream"),
                                  Hand.action_low, Hand.action_high)
        ctrl.reset(np.array([0.0, 130.0]))
        for row in rows:
            a = ctrl.act(row, np.array([0.0, 130.0, 0.0]), np.eye(3))
            assert np.isfinite(a).all()
        runs[name] = (model.stream_pose(), ctrl.buffer.array(), ctrl.gated_rows)
    np.testing.assert_allclose(runs["bad"][0], runs["clean"][0], atol=1e-5)
    np.testing.assert_array_equal(runs["bad"][1], runs["clean"][1])
    assert runs["bad"][2] == 1 and runs["clean"][2] == 0
