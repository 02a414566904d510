"""Fixtures of the estimator tests: synthetic systems with known answers and a fake ModelSet."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from reference import Synthetic, make_synthetic  # noqa: E402

from hapticpose.data.episode import Episode  # noqa: E402
from hapticpose.data.features import feature_set  # noqa: E402


class FakeModels:
    """A ModelSet stand-in whose 'learned' models are exact functions of the features.

    features[:, 0:3] carry the measurement z_t, features[:, 3:6] a cumulative odometry whose
    differences are the motion prior. The estimators' view of a model set
    (`hapticpose.estimation.contracts.EstimationModels`).
    """

    window = 5
    history = 2
    feature_set = feature_set(7)
    manifest: dict = {}
    calibration = None
    envelope = None

    def __init__(self, R: np.ndarray, Q: np.ndarray):
        self.R = np.asarray(R, dtype=np.float64)
        self.Q = np.asarray(Q, dtype=np.float64)

    def measure(self, features, glance=None):
        return np.array(features[:, :3]), np.repeat(self.R[None], len(features), axis=0)

    def motion(self, features, action, glance=None):
        d = np.diff(features[:, 3:], axis=0)
        return d, np.repeat(self.Q[None], len(d), axis=0)

    def measure_window(self, window, glance=None, start=None):
        assert window.shape == (self.window, 6)
        return np.array(window[-1, :3]), self.R.copy()

    def motion_step(self, window_prev, features_now, action, glance=None):
        assert window_prev.shape == (self.window, 6)
        return features_now[3:] - window_prev[-1, 3:], self.Q.copy()


def episode_from_synthetic(syn: Synthetic) -> Episode:
    """An Episode whose features encode the synthetic measurements and odometry."""
    odo = np.vstack([np.zeros(3), np.cumsum(syn.delta, axis=0)])
    return Episode(name="synthetic", object="synthetic", time=syn.time,
                   features=np.hstack([syn.z, odo]), action=np.zeros((len(syn.time), 2)),
                   pose=syn.s)


@pytest.fixture
def synthetic() -> Synthetic:
    return make_synthetic(300, np.random.default_rng(1), fraction=0.9, tau_s=10.0)


@pytest.fixture
def fake_models(synthetic: Synthetic) -> FakeModels:
    return FakeModels(synthetic.R[0], synthetic.Q[0])
