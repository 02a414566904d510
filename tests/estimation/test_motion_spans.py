"""`motion.span_errors`: h-step sums of a motion prior against the truth."""

from __future__ import annotations

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.estimation.motion import span_errors


class _NoisyPrior:
    """The true steps plus white noise of variance ``var`` and a constant velocity error."""

    def __init__(self, var: float, drift: float, seed: int):
        self.var, self.drift, self.rng = var, drift, np.random.default_rng(seed)

    def _needs_glance(self) -> bool:
        return False

    def motion(self, features, action, glance=None):  # noqa: ANN001, ANN201
        steps = self.truth[1:len(features)] - self.truth[:len(features) - 1]
        noise = self.rng.normal(0.0, np.sqrt(self.var), steps.shape) + self.drift
        return steps + noise, np.full(steps.shape, self.var)


def _episode(rows: int, rng: np.random.Generator) -> Episode:
    pose = np.cumsum(rng.normal(0.0, 0.3, (rows, 3)), axis=0) * [1.0, 1.0, 0.01]
    return Episode(name="walk", object="synthetic", time=np.arange(rows) * 0.1,
                   features=np.zeros((rows, 6)), action=np.zeros((rows, 2)), pose=pose)


def _profile(drift: float) -> dict[int, float]:
    rng = np.random.default_rng(0)
    out: dict[int, list] = {}
    for k in range(20):
        ep = _episode(300, rng)
        prior = _NoisyPrior(0.04, drift, k)
        prior.truth = ep.pose
        for h, (err, true, var) in span_errors(prior, [ep], (1, 10, 80)).items():
            np.testing.assert_allclose(true, ep.pose[h:] - ep.pose[:-h], atol=1e-12)
            np.testing.assert_allclose(var, h * 0.04)
            out.setdefault(h, []).append(np.mean(err[:, :2] ** 2 / var[:, :2]))
    return {h: float(np.mean(v)) for h, v in out.items()}


def test_independent_errors_give_a_flat_profile_and_a_drift_a_rising_one():
    white = _profile(0.0)
    assert all(abs(v - 1.0) < 0.15 for v in white.values()), white
    drifting = _profile(0.05)     # 0.05 per step against σ 0.2: invisible at h = 1
    assert drifting[1] < 1.2 and drifting[80] > 3.0 * drifting[10] > 3.0, drifting


def test_horizons_no_episode_is_longer_than_are_left_out():
    rng = np.random.default_rng(1)
    ep = _episode(12, rng)
    prior = _NoisyPrior(0.04, 0.0, 0)
    prior.truth = ep.pose
    assert set(span_errors(prior, [ep], (1, 10, 80))) == {1, 10}
