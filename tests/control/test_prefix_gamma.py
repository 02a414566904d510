"""The prefix-shared exact Γ of the rollouts against the plain re-run of every window."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticpose.control.prefix_gamma import PrefixSharedLSTMGamma, prefix_shared_poses
from hapticpose.control.rollout import rollout
from tests.control.toy import LinearToyModel


def _lstm_gamma(features: int, seed: int = 0):
    """An untrained 2-member LSTM Γ with data-like standardisation, start-relative angles."""
    from hapticpose.data.features import feature_set
    from hapticpose.estimation.observation.lstm import LSTMObservationModel
    from hapticpose.estimation.observation.nets import WindowEnsemble
    from hapticpose.estimation.observation.windows import PoseCoder

    fs = feature_set(features)
    obs = LSTMObservationModel(fs, 5, members=2, start_relative=(0, 1))
    obs.start_base = np.array([0.3, 0.3])
    obs.coder = PoseCoder(np.array([0.0, 120.0]), np.array([8.0, 8.0]), 0.2)
    cols = list(fs.columns)
    mean, scale = np.asarray(OFFSET)[cols], np.asarray(SCALE)[cols]
    extra = (np.array([0.0, 120.0, 1.0, 0.0]), np.array([8.0, 8.0, 0.1, 0.1])) \
        if fs.glance else (None, None)
    obs._set_net(WindowEnsemble(obs.net_config, 2, cols, 5, mean, scale, 4, *extra,
                                torch.Generator().manual_seed(seed)))
    return obs


SCALE = (0.1, 0.1, 50.0, 50.0, 30.0, 30.0)
OFFSET = (0.25, 0.25, -90.0, 90.0, 70.0, 50.0)


class _Episode:
    """Random data-like features and a first pose (what the tests read of an episode)."""

    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        steps = rng.standard_normal((12, 6)) * 0.05 * np.asarray(SCALE)
        self.features = np.asarray(OFFSET) + np.cumsum(steps, 0)
        self.pose = np.array([[1.0, 118.0, 0.1]])


@pytest.fixture(scope="module")
def lstm_sets():
    return {f: _lstm_gamma(f, seed=f) for f in (7, 9)}, [_Episode(i) for i in range(8)]


def _traj(ep, length: int, horizon: int, m: int, seed: int) -> torch.Tensor:
    """(m, L + H, 6): the episode's first L rows, then random data-like predicted rows."""
    g = torch.Generator().manual_seed(seed)
    buf = torch.tensor(ep.features[:length], dtype=torch.float32)
    scale = torch.as_tensor(ep.features.std(0) + 1e-3, dtype=torch.float32)
    steps = torch.randn((m, horizon, 6), generator=g) * 0.3 * scale
    pred = buf[-1] + torch.cumsum(steps, 1)
    return torch.cat([buf.expand(m, length, 6), pred], 1)


@pytest.mark.parametrize("features", [7, 9])
@pytest.mark.parametrize("length, horizon", [(5, 10), (5, 1), (5, 3), (7, 4), (4, 6)])
def test_prefix_shared_gamma_equals_the_window_rerun(lstm_sets, features, length, horizon):
    sets, eps = lstm_sets
    obs = sets[features]
    assert PrefixSharedLSTMGamma.supports(obs)
    ep = eps[length]
    m, w = 37, obs.window
    traj = _traj(ep, length, horizon, m, seed=length * 10 + horizon)
    glance = torch.as_tensor(ep.pose[0], dtype=torch.float32) if features == 9 else None
    start = torch.as_tensor(ep.features[0], dtype=torch.float32)
    # the plain path: every window unfolded and run from a zero state
    wins = traj.unfold(1, w, 1)[:, -horizon:].permute(0, 1, 3, 2).reshape(m * horizon, w, 6)
    g = None if glance is None else glance.reshape(1, 3).expand(m * horizon, 3)
    ref = obs.torch_predict(wins, g, start=start.expand(m * horizon, 6)).reshape(m, horizon, 3)
    fast = prefix_shared_poses(obs, traj, length, horizon, glance, start)
    # float32 rounding of a different association: 1e-4 mm / rad on poses of ~100 mm
    torch.testing.assert_close(fast, ref, rtol=0.0, atol=1e-4)
    # bf16: the same bound as the window path's own bf16 (tests/control/test_rollout_models)
    fast16 = prefix_shared_poses(obs, traj, length, horizon, glance, start, bf16=True)
    assert float((fast16[..., :2] - ref[..., :2]).abs().max()) < 0.5


def test_prefix_gamma_changes_only_speed_in_a_rollout(lstm_sets):
    """`rollout` through a model whose `observe_rollout` is the fast path equals the default."""
    sets, eps = lstm_sets
    obs, ep = sets[7], eps[0]
    start = torch.as_tensor(ep.features[0], dtype=torch.float32)

    class Plain(LinearToyModel):
        window, history = 5, 2

        def observe(self, window, glance=None):
            return obs.torch_predict(window, start=start.expand(len(window), 6))

    class Fast(Plain):
        def observe_rollout(self, traj, length, horizon, glance=None):
            return prefix_shared_poses(obs, traj, length, horizon, None, start)

    buf = torch.tensor(ep.features[:5], dtype=torch.float32)
    acts = torch.rand((64, 10, 2), generator=torch.Generator().manual_seed(1)) * 0.035 - 0.015
    ref, got = rollout(Plain(), buf, acts), rollout(Fast(), buf, acts)
    torch.testing.assert_close(got.features, ref.features)
    torch.testing.assert_close(got.pose, ref.pose, rtol=0.0, atol=1e-4)


def test_prefix_gamma_refuses_a_missing_start(lstm_sets):
    from hapticpose.estimation.observation.windows import ModelInputError

    sets, eps = lstm_sets
    traj = _traj(eps[0], 5, 3, 4, seed=0)
    with pytest.raises(ModelInputError, match="first row"):
        prefix_shared_poses(sets[7], traj, 5, 3)
    with pytest.raises(ValueError, match="traj must have shape"):
        prefix_shared_poses(sets[7], traj, 5, 4, start=traj[0, 0])
    assert PrefixSharedLSTMGamma.try_build(object()) is None
    assert not PrefixSharedLSTMGamma.supports(np.zeros(3))
