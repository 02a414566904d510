"""Toy linear systems with known optima for the controller tests (not library code)."""

from __future__ import annotations

import numpy as np
import torch

from hapticpose.control.rollout import RolloutModel
from hapticpose.drivers.base import Hand, HapticSample
from hapticpose.estimation.base import Filter

#: mm of object motion per action unit: with the hand's bounds, -1.5..2 mm per step per axis.
GAIN_MM = 100.0


class LinearToyModel(RolloutModel):
    """Features [px/GAIN, py/GAIN, 0, 0, 0, 0]; x_{t+1} = x_t + [a, 0...]; Γ reads x·GAIN.

    The critic's σ grows with |y| (so the covariance-aware costs prefer low |y|); the transition
    variance grows with the action size.
    """

    window = 3
    history = 2

    def __init__(self, sigma_slope: float = 0.0, transition_std: float = 0.0):
        self.sigma_slope = sigma_slope
        self.transition_std = transition_std

    def transition(self, history, action):
        delta = torch.zeros((history.shape[0], 6), dtype=history.dtype)
        delta[:, :2] = action
        return delta

    def transition_var(self, history, action):
        if self.transition_std == 0.0:
            return None
        v = torch.zeros((history.shape[0], 6), dtype=history.dtype)
        v[:, :2] = (self.transition_std * action.abs()) ** 2
        return v

    def observe(self, window, glance=None):
        last = window[:, -1]
        out = torch.zeros((window.shape[0], 3), dtype=window.dtype)
        out[:, :2] = last[:, :2] * GAIN_MM
        return out

    def critic_sigma(self, window, glance=None):
        y = window[:, -1, 1] * GAIN_MM
        s = 0.5 + self.sigma_slope * y.abs()
        return torch.stack([s, s, torch.full_like(s, 0.01)], -1)


class ToyHand(Hand):
    """The toy system as a `Hand`: true position = features·GAIN, optional drop outside a disc."""

    def __init__(self, start_mm=(0.0, 0.0), noise_mm: float = 0.0, seed: int = 0,
                 drop_radius_mm: float | None = None, x_max_mm: float | None = None):
        self.x_max_mm = x_max_mm          # a wall the object cannot pass (unreachable goals)
        self.start = np.asarray(start_mm, dtype=np.float64)
        self.noise_mm = noise_mm
        self.rng = np.random.default_rng(seed)
        self.drop_radius_mm = drop_radius_mm
        self.x = np.zeros(6)
        self.t = 0.0
        self._end = None

    def _sample(self):
        return HapticSample.from_features(self.t, self.x)

    def grasp(self):
        self.x = np.zeros(6)
        self.x[:2] = self.start / GAIN_MM
        self.t = 0.0
        self._end = None
        return self._sample()

    def read(self):
        return self._sample()

    def apply(self, action):
        from hapticpose.drivers.base import EpisodeEnded
        a = self.clip_action(action)
        self.x[:2] += a + self.rng.normal(0.0, self.noise_mm / GAIN_MM, 2)
        if self.x_max_mm is not None:
            self.x[0] = min(self.x[0], self.x_max_mm / GAIN_MM)
        self.t += 0.1
        r = float(np.hypot(*self.true_pose()[:2]))
        if self.drop_radius_mm is not None and r > self.drop_radius_mm:
            self._end = "drop"
            raise EpisodeEnded("drop")
        return self._sample()

    def release(self):
        pass

    def true_pose(self):
        return np.array([self.x[0] * GAIN_MM, self.x[1] * GAIN_MM, 0.0])


class ToyFilter(Filter):
    """Belief = the toy Γ reading plus a fixed offset, with a fixed covariance."""

    def __init__(self, cov_mm2: float = 0.25, offset_mm=(0.0, 0.0)):
        self.cov = np.diag([cov_mm2, cov_mm2, 1e-4])
        self.offset = np.array([*offset_mm, 0.0])

    def reset(self, glance=None):
        pass

    def step(self, features, action, time_s=None):
        f = np.asarray(features)
        return np.array([f[0] * GAIN_MM, f[1] * GAIN_MM, 0.0]) + self.offset, self.cov.copy()

    def estimate(self, episode, glance=None):
        raise NotImplementedError
