"""Cost functions: the classes agree with the pure functions; closed forms agree with numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticpose.control.costs import (
    CHI2_2DOF_95,
    ExpectedPositionCost,
    ShootingCost,
    critic_cost,
    expected_cost,
    fused_position_cov,
    region95_inside,
    region95_radius_mm,
    shooting_cost,
)


def _data(seed=0, m=6, h=4):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn((m, h, 2), generator=g) * 5
    sigma = torch.rand((m, h, 3), generator=g) * 3 + 0.1
    a = torch.randn((m, h, 2, 2), generator=g)
    prior = a @ a.transpose(-1, -2) + 0.1 * torch.eye(2)
    return pos, sigma, prior, torch.tensor([1.0, -2.0])


def test_shooting_class_matches_function_and_hand_formula():
    pos, sigma, _, goal = _data()
    for w1, w2 in ((1.0, 0.0), (0.8, 0.2)):
        c = ShootingCost(w1, w2)
        torch.testing.assert_close(c(pos, sigma, goal), shooting_cost(pos, sigma, goal, w1, w2))
        manual = (w1 * ((pos - goal) ** 2).sum(-1) + w2 * (sigma[..., 0] ** 2 + sigma[..., 1] ** 2)
                  ).sum(-1)
        torch.testing.assert_close(c(pos, sigma, goal), manual)
    assert not ShootingCost(1.0, 0.0).uses_critic and ShootingCost(0.8, 0.2).uses_critic
    torch.testing.assert_close(critic_cost(sigma), sigma[..., 0] ** 2 + sigma[..., 1] ** 2)


def test_fused_cov_matches_information_form():
    _, sigma, prior, _ = _data(1)
    r = sigma[..., :2] ** 2
    fused = fused_position_cov(prior, r).double().numpy()
    p, rr = prior.double().numpy(), r.double().numpy()
    for i in range(p.shape[0]):
        for t in range(p.shape[1]):
            ref = np.linalg.inv(np.linalg.inv(p[i, t]) + np.diag(1.0 / rr[i, t]))
            np.testing.assert_allclose(fused[i, t], ref, rtol=1e-3, atol=1e-4)


def test_expected_cost_class_matches_function():
    pos, sigma, prior, goal = _data(2)
    c = ExpectedPositionCost(use_critic=True)
    torch.testing.assert_close(c(pos, prior, sigma, goal),
                               expected_cost(pos, fused_position_cov(prior, sigma[..., :2] ** 2),
                                             goal))
    torch.testing.assert_close(ExpectedPositionCost(False)(pos, prior, sigma, goal),
                               expected_cost(pos, prior, goal))
    entries = torch.stack([prior[..., 0, 0], prior[..., 0, 1], prior[..., 1, 1]])
    for critic in (True, False):
        cost = ExpectedPositionCost(critic)
        torch.testing.assert_close(cost.from_entries(pos, entries, sigma, goal),
                                   cost(pos, prior, sigma, goal))
    with pytest.raises(ValueError):
        c.from_entries(pos, entries[:2], sigma, goal)
    # E‖p − g‖² by Monte Carlo for one (m, τ) matches ‖μ − g‖² + tr Σ.
    rng = np.random.default_rng(0)
    mu, cov = pos[0, 0].double().numpy(), prior[0, 0].double().numpy()
    samples = rng.multivariate_normal(mu, cov, 200_000)
    mc = float(((samples - goal.double().numpy()) ** 2).sum(1).mean())
    closed = float(((mu - goal.double().numpy()) ** 2).sum() + np.trace(cov))
    assert abs(mc - closed) < 0.02 * closed


def test_region95():
    cov = np.diag([4.0, 1.0])
    assert abs(region95_radius_mm(cov) - np.sqrt(CHI2_2DOF_95 * 4.0)) < 1e-9
    full = np.zeros((3, 3))
    full[:2, :2] = np.diag([1.0, 1.0])
    full[2, 2] = 1.0
    assert region95_inside(np.array([1.0, 0.0, 0.0]), full, np.zeros(2), 4.0)      # 1 + 2.45
    assert not region95_inside(np.array([2.0, 0.0, 0.0]), full, np.zeros(2), 4.0)  # 2 + 2.45


def test_support_penalty():
    from hapticpose.control.costs import support_penalty

    low = torch.tensor([-float("inf"), -float("inf"), -100.0, 20.0, -float("inf"), -float("inf")])
    high = torch.tensor([float("inf"), float("inf"), -20.0, 100.0, float("inf"), float("inf")])
    f = torch.zeros((3, 2, 6))
    f[:, :, 2], f[:, :, 3] = -50.0, 50.0          # inside: free
    f[1, 1, 3] = 108.0                             # 10% of the 80-unit width above the band
    f[2, 0, 0] = 1e6                               # unconstrained column
    pen = support_penalty(f, low, high, 1000.0)
    torch.testing.assert_close(pen, torch.tensor([0.0, 10.0, 0.0]))


def test_band_keeps_mpc_inside_loads():
    """With a band on feature 1 (the toy's y), MPC stops short of a goal outside the band."""
    from hapticpose.control.mpc import MPCConfig, RandomShootingMPC
    from hapticpose.drivers.base import Hand
    from tests.control.toy import LinearToyModel

    ctrl = RandomShootingMPC(LinearToyModel(), MPCConfig(samples=500), Hand.action_low,
                             Hand.action_high)
    low = np.full(6, -np.inf)
    high = np.full(6, np.inf)
    high[1] = 0.05                                  # y ≤ 5 mm in toy units
    low[1] = -0.05
    ctrl.set_feature_band(low, high, 1e5)
    ctrl.reset(np.array([0.0, 20.0]))
    feats, ys = np.zeros(6), []
    for _ in range(20):
        a = ctrl.act(feats, np.array([feats[0] * 100, feats[1] * 100, 0.0]), np.eye(3))
        feats = feats.copy()
        feats[:2] += a
        ys.append(feats[1] * 100)
    assert max(ys) < 6.0 and ys[-1] > 3.0
