"""The estimator in a child process, and the overlapped control loop it enables."""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.control.estimator_process import EstimatorProcess, EstimatorProcessError
from hapticpose.control.runner import run_reach
from tests.control.test_controllers import GOAL, make
from tests.control.toy import ToyFilter, ToyHand


class _SubmittingToyFilter(ToyFilter):
    """ToyFilter with the submit / collect interface, so `run_reach` overlaps the controller."""

    def __init__(self):
        super().__init__()
        self.pending = None
        self.submits = 0

    def submit(self, features, action):
        assert self.pending is None, "collect before the next submit"
        self.pending = self.step(features, action)
        self.submits += 1

    def collect(self):
        out, self.pending = self.pending, None
        return out


@pytest.mark.parametrize("kind", ["mpc", "mpc-critic", "mpc-cov"])
def test_prepared_steps_act_exactly_as_unprepared(kind):
    """prepare() then act() is the same computation as act() alone: same actions, same path."""
    plain = run_reach(ToyHand(), make(kind, samples=100), ToyFilter(), GOAL, max_steps=30)
    filt = _SubmittingToyFilter()
    overlapped = run_reach(ToyHand(), make(kind, samples=100), filt, GOAL, max_steps=30)
    assert filt.submits == len(overlapped.actions) > 0
    np.testing.assert_array_equal(overlapped.actions, plain.actions)
    np.testing.assert_array_equal(overlapped.true_pose, plain.true_pose)


def test_act_refuses_features_other_than_the_prepared():
    ctrl = make("mpc", samples=20)
    ctrl.reset(GOAL)
    ctrl.prepare(np.zeros(6))
    with pytest.raises(ValueError, match="prepare"):
        ctrl.act(np.ones(6), np.zeros(3), np.eye(3))


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A small trained model set on disk (synthetic episodes, 2 epochs)."""
    from hapticpose.estimation.training import TrainConfig, train
    from tests.models.test_start_relative import synthetic_episodes

    eps = synthetic_episodes(n=16, rows=30, seed=3)
    models, _ = train(TrainConfig(features=7, observation="lstm", epochs=2, members=1,
                                  progress=False), episodes=eps)
    out = tmp_path_factory.mktemp("models")
    models.save(out)
    return out, eps[0]


def test_process_gives_the_in_process_estimates(model_dir):
    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.registry import make_estimator

    directory, episode = model_dir
    local = make_estimator("pf", ModelSet.load(directory), seed=4)
    with EstimatorProcess(directory, "pf", seed=4) as remote:
        for _ in range(2):                                   # reset restarts the episode
            local.reset(None)
            remote.reset(None)
            for t in range(12):
                action = None if t == 0 else episode.action[t - 1]
                want = local.step(episode.features[t], action)
                remote.submit(episode.features[t], action)
                got = remote.collect()
                np.testing.assert_array_equal(got[0], want[0])
                np.testing.assert_array_equal(got[1], want[1])
        remote_traj, local_traj = remote.estimate(episode), local.estimate_online(episode)
        np.testing.assert_array_equal(remote_traj.mean, local_traj.mean)
        np.testing.assert_array_equal(remote_traj.cov, local_traj.cov)
        with pytest.raises(EstimatorProcessError, match="collect"):
            remote.submit(episode.features[0], None)
            remote.submit(episode.features[1], episode.action[0])
        remote.collect()
        with pytest.raises(EstimatorProcessError, match="nothing submitted"):
            remote.collect()
        with pytest.raises(ValueError, match="shape"):
            remote.submit(np.zeros(5), None)


def test_process_errors_are_raised_not_hung(model_dir, tmp_path):
    directory, episode = model_dir
    with pytest.raises(EstimatorProcessError, match="start"):
        EstimatorProcess(tmp_path / "no-models", "pf")
    remote = EstimatorProcess(directory, "pf", timeout_s=20)
    # a call that fails in the child (a glance that is not a (3,) pose) is reported with the
    # child's exception, and the process keeps serving
    with pytest.raises(EstimatorProcessError, match="glance") as failed:
        remote.reset(np.zeros(2))
    # one line for the user (the child's exception); the whole traceback kept beside it
    assert "\n" not in str(failed.value) and str(failed.value).startswith(
        "estimator process failed during reset: ")
    assert "Traceback (most recent call last)" in failed.value.child_traceback
    remote.reset(None)
    mean, cov = remote.step(np.full(6, np.nan), None)   # gated: the uninformed prior, no error
    assert np.isfinite(mean).all() and np.linalg.eigvalsh(cov).min() > 0
    remote.reset(None)
    remote.step(episode.features[0], None)
    remote._process.kill()                                   # an unplugged worker
    remote._process.join(5)
    with pytest.raises(EstimatorProcessError, match="died|gone"):
        remote.step(episode.features[1], episode.action[0])
    remote.close()
    remote.close()                                           # idempotent
