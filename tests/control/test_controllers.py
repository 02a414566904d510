"""Controllers on a toy linear system with a known optimum: costs fall, goals are reached."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticpose.control.haptic_servo import HapticServo, ServoConfig, servo_action, servo_matrix
from hapticpose.control.mpc import MPCConfig, RandomShootingMPC
from hapticpose.control.mpc_cov import CovarianceAwareMPC, MPCCovConfig
from hapticpose.control.open_loop import OpenLoop
from hapticpose.control.rollout import (
    FeatureBuffer,
    linearize_observe,
    observe_jacobian,
    rollout,
)
from hapticpose.control.runner import run_reach
from hapticpose.control.visual import VisualMPC, VisualServo
from hapticpose.drivers.base import Hand
from tests.control.toy import GAIN_MM, LinearToyModel, ToyFilter, ToyHand

LOW, HIGH = Hand.action_low, Hand.action_high
GOAL = np.array([9.0, -6.0])


def make(kind: str, seed: int = 0, samples: int = 300, model=None, hand=None,
         gamma_mode: str = "exact"):
    model = model or LinearToyModel(sigma_slope=0.2, transition_std=0.5)
    if kind == "mpc":
        return RandomShootingMPC(model, MPCConfig(samples=samples, seed=seed,
                                                  gamma_mode=gamma_mode), LOW, HIGH)
    if kind == "mpc-critic":
        return RandomShootingMPC(model, MPCConfig(samples=samples, w1=0.8, w2=0.2, seed=seed,
                                                  gamma_mode=gamma_mode), LOW, HIGH)
    if kind == "mpc-cov":
        return CovarianceAwareMPC(model, MPCCovConfig(samples=samples, seed=seed,
                                                      gamma_mode=gamma_mode), LOW, HIGH)
    if kind == "ol":
        planner = RandomShootingMPC(model, MPCConfig(samples=samples, w1=0.8, w2=0.2, seed=seed),
                                    LOW, HIGH)
        return OpenLoop(planner, model, np.zeros(6), max_steps=40)
    if kind == "hs":
        return HapticServo(ServoConfig(), LOW, HIGH)
    if kind == "vs":
        return VisualServo(hand, ServoConfig(), LOW, HIGH)
    if kind == "mpc-vis":
        return VisualMPC(hand, model, MPCConfig(samples=samples, seed=seed), LOW, HIGH)
    raise KeyError(kind)


@pytest.mark.parametrize("kind", ["mpc", "mpc-critic", "mpc-cov", "ol", "mpc-vis"])
def test_model_based_controllers_reach_the_toy_goal(kind):
    hand = ToyHand()
    ctrl = make(kind, hand=hand)
    out = run_reach(hand, ctrl, ToyFilter(), GOAL, max_steps=60)
    assert out.end == "done", out.end
    assert out.goal_error_mm < 2.5
    assert out.success
    # Known optimum: the 10.8 mm goal needs ≥ 4 steps at the bounds to get within 4 mm (2 mm/step
    # in +x, 1.5 mm/step in -y); a sane planner should not need more than 3× the 6 to the goal.
    assert 4 <= len(out.actions) <= 20


@pytest.mark.parametrize("kind", ["mpc", "mpc-critic", "mpc-cov"])
def test_linear_gamma_variants_reach_the_toy_goal(kind):
    # The toy Γ is linear, so its expansion is exact: same behaviour as the network path.
    hand = ToyHand()
    out = run_reach(hand, make(kind, gamma_mode="linear"), ToyFilter(), GOAL, max_steps=60)
    assert out.end == "done" and out.success and 4 <= len(out.actions) <= 20


@pytest.mark.parametrize("gamma_mode", ["exact", "linear"])
@pytest.mark.parametrize("kind", ["mpc", "mpc-critic", "mpc-cov"])
def test_best_predicted_cost_goes_down(kind, gamma_mode):
    hand = ToyHand()
    ctrl = make(kind, gamma_mode=gamma_mode)
    filt = ToyFilter()
    sample = hand.grasp()
    ctrl.reset(GOAL)
    mean, cov = filt.step(sample.features, None)
    costs = []
    for _ in range(8):
        a = ctrl.act(sample.features, mean, cov)
        costs.append(ctrl.last_cost)
        sample = hand.apply(a)
        mean, cov = filt.step(sample.features, a)
    assert costs[-1] < 0.3 * costs[0]
    assert np.all(np.diff(costs[:5]) < 0)


def test_first_action_matches_known_optimum():
    """Goal far in +x only: the optimal first action is (+max, +max)/2-ish in x → a = (0.02, 0)."""
    ctrl = make("mpc", samples=2000)
    ctrl.reset(np.array([30.0, 0.0]))
    a = ctrl.act(np.zeros(6), np.zeros(3), np.eye(3))
    assert a[0] > 0.016
    assert abs(a[1]) < 0.006


@pytest.mark.parametrize("kind", ["mpc", "mpc-critic", "mpc-cov", "ol", "hs"])
def test_action_bounds_hold(kind):
    low, high = np.array([-0.01, -0.003]), np.array([0.004, 0.02])
    model = LinearToyModel()
    if kind == "mpc":
        ctrl = RandomShootingMPC(model, MPCConfig(samples=200), low, high)
    elif kind == "mpc-critic":
        ctrl = RandomShootingMPC(model, MPCConfig(samples=200, w1=0.8, w2=0.2), low, high)
    elif kind == "mpc-cov":
        ctrl = CovarianceAwareMPC(model, MPCCovConfig(samples=200, noise_fraction=3.0), low, high)
    elif kind == "ol":
        ctrl = OpenLoop(RandomShootingMPC(model, MPCConfig(samples=200), low, high), model,
                        np.zeros(6), max_steps=15)
    else:
        ctrl = HapticServo(ServoConfig(), low, high)
    rng = np.random.default_rng(3)
    for g in rng.uniform(-40, 40, (4, 2)):
        ctrl.reset(g)
        for _ in range(5):
            a = ctrl.act(np.zeros(6), np.zeros(3), np.eye(3))
            assert a.shape == (2,)
            assert np.all(a >= low - 1e-7) and np.all(a <= high + 1e-7), a


@pytest.mark.parametrize("kind", ["mpc", "mpc-critic", "mpc-cov", "ol"])
def test_same_seed_same_actions(kind):
    def actions(seed):
        hand = ToyHand(noise_mm=0.3, seed=1)
        out = run_reach(hand, make(kind, seed=seed), ToyFilter(), GOAL, max_steps=12)
        return out.actions
    a, b, c = actions(5), actions(5), actions(6)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_haptic_servo_is_the_paper_map():
    m = servo_matrix(200.0, 200.0)
    np.testing.assert_allclose(m, [[0.005, 0.005], [-0.005, 0.005]])
    a = servo_action(np.array([2.0, 1.0]), np.zeros(3), m, np.full(2, -1.0), np.full(2, 1.0))
    np.testing.assert_allclose(a, [0.015, -0.005])
    ctrl = HapticServo(ServoConfig(), LOW, HIGH)
    ctrl.reset(np.array([2.0, 1.0]))
    np.testing.assert_allclose(ctrl.act(np.zeros(6), np.zeros(3), np.eye(3)), [0.015, -0.005])


def test_visual_servo_uses_truth_not_belief():
    hand = ToyHand(start_mm=(0.0, 0.0))
    # The belief is 5 mm off; VS ignores it and reaches the true goal.
    out = run_reach(hand, make("vs", hand=hand), ToyFilter(offset_mm=(5.0, 0.0)),
                    np.array([0.0, 8.0]), max_steps=200)
    assert out.goal_error_mm < 2.0


def test_mpc_cov_prefers_confident_states_and_stops_on_region():
    """Two goals at equal distance: MPC-cov's cost ranks the low-σ path cheaper; it does not
    stop while the 95% region is wider than the tolerance."""
    model = LinearToyModel(sigma_slope=2.0)
    ctrl = CovarianceAwareMPC(model, MPCCovConfig(samples=50), LOW, HIGH)
    ctrl.reset(np.array([0.0, 0.0]))
    buf = torch.zeros((model.buffer_length, 6))
    hold = torch.zeros((2, 10, 2))
    hold[1, :, 1] = 0.01   # moves to |y| > 0 where the critic is unsure
    hold[0, :, 0] = 0.01   # same distance in x where it is sure
    costs = ctrl.score(ctrl.roll_out(buf, hold), np.zeros(3), np.eye(3))
    assert costs[0] < costs[1]
    wide = np.diag([4.0, 4.0, 1e-3])     # 95% radius 4.9 mm > 4 mm
    assert not ctrl.done(np.zeros(3), wide)
    assert ctrl.done(np.zeros(3), np.diag([1.0, 1.0, 1e-3]))   # radius 2.45 mm


def test_mpc_cov_stops_near_the_best_reachable_expected_error():
    """A belief that never fits the tolerance (95% radius 4.9 mm) and a goal 1.5 mm beyond a
    wall: the best reachable expected squared error is 1.5² + tr Σ = 10.25 mm². MPC-cov must
    stop near it, well within the budget, instead of pushing on until the budget runs out."""
    goal = np.array([9.0, -6.0])
    hand = ToyHand(x_max_mm=goal[0] - 1.5)
    ctrl = CovarianceAwareMPC(LinearToyModel(sigma_slope=0.2, transition_std=0.5),
                              MPCCovConfig(samples=300, stop_mean_mm=2.0, patience=3,
                                           min_improvement_mm2=0.5), LOW, HIGH)
    belief = ToyFilter(cov_mm2=4.0)
    out = run_reach(hand, ctrl, belief, goal, max_steps=150)
    assert out.end == "done", out.end
    assert len(out.actions) < 60, len(out.actions)
    best = 1.5 ** 2 + 8.0
    final = float(((out.mean[-1, :2] - goal) ** 2).sum() + np.trace(out.cov[-1, :2, :2]))
    assert final < best + 1.0, final
    assert out.success                       # true error ≤ 4 mm although never "sure" of it


def test_expected_error_stall_rule():
    from hapticpose.control.tuning import expected_error_stalled, expected_sq_error_mm2

    assert expected_sq_error_mm2(np.array([3.0, 4.0, 0.0]), np.diag([1.0, 2.0, 9.0]),
                                 np.zeros(2)) == pytest.approx(28.0)
    falling = [20.0, 15.0, 11.0, 9.0, 8.0]
    assert not expected_error_stalled(falling, 3, 0.5)
    assert expected_error_stalled(falling + [8.2, 7.9, 8.1], 3, 0.5)     # < 0.5 mm² better
    assert not expected_error_stalled(falling + [8.2, 7.0, 8.1], 3, 0.5)
    assert not expected_error_stalled([1.0, 1.0, 1.0], 3, 0.5)           # too short to tell


@pytest.mark.parametrize("margin, done", [(0.0, True), (1.0, False)])
def test_mpc_cov_stop_margin(margin, done):
    """Mean 1.5 mm off, 95% radius 2.45 mm: inside 4 mm, not inside 4 − 1 mm."""
    ctrl = CovarianceAwareMPC(LinearToyModel(), MPCCovConfig(samples=10, region_margin_mm=margin),
                              LOW, HIGH)
    ctrl.reset(np.array([1.5, 0.0]))
    assert ctrl.done(np.zeros(3), np.diag([1.0, 1.0, 1e-3])) is done


def test_rollout_matches_stepwise_loop():
    model = LinearToyModel(sigma_slope=0.3, transition_std=0.2)
    gen = torch.Generator().manual_seed(0)
    actions = torch.rand((7, 5, 2), generator=gen) * 0.03 - 0.01
    buf = torch.zeros((model.buffer_length, 6))
    buf[:, 0] = 0.05
    res = rollout(model, buf, actions, with_var=True)
    for i in range(7):
        x = buf[-1].clone()
        var = torch.zeros(6)
        for t in range(5):
            x = x + model.transition(buf[None, -3:], actions[i, t][None])[0]
            var = var + model.transition_var(buf[None, -3:], actions[i, t][None])[0]
            torch.testing.assert_close(res.features[i, t], x)
            torch.testing.assert_close(res.feature_var[i, t], var)
            torch.testing.assert_close(res.pose[i, t, :2], x[:2] * GAIN_MM)
            s = 0.5 + 0.3 * abs(float(x[1]) * GAIN_MM)
            assert abs(float(res.sigma[i, t, 0]) - s) < 1e-4
    jac = observe_jacobian(model, buf)
    expected = torch.zeros((3, 6))
    expected[0, 0] = expected[1, 1] = GAIN_MM
    torch.testing.assert_close(jac, expected, atol=1e-2, rtol=1e-3)
    lin = linearize_observe(model, buf)
    torch.testing.assert_close(lin.newest_row, expected, atol=1e-2, rtol=1e-3)
    assert float(lin.jacobian[:, :-1].abs().max()) < 1e-2     # Γ reads only the newest row
    res_lin = rollout(model, buf, actions, with_var=True, linear_gamma=lin)
    torch.testing.assert_close(res_lin.pose, res.pose, atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(res_lin.sigma, res.sigma)


def test_unknown_gamma_mode_is_refused():
    with pytest.raises(ValueError):
        MPCConfig(gamma_mode="cubic")
    with pytest.raises(ValueError):
        MPCCovConfig(gamma_mode="cubic")


def test_feature_buffer_pads_with_row_zero():
    b = FeatureBuffer(3)
    b.push(np.arange(6.0))
    np.testing.assert_array_equal(b.array(), np.repeat(np.arange(6.0)[None], 3, 0))
    b.push(np.ones(6))
    assert b.array()[-1, 0] == 1.0 and b.array()[0, 0] == 0.0
    with pytest.raises(ValueError):
        b.push(np.ones(5))


def test_drop_counts_as_failure():
    hand = ToyHand(drop_radius_mm=5.0)
    out = run_reach(hand, make("hs"), ToyFilter(), np.array([10.0, 0.0]), max_steps=50)
    assert out.end == "drop" and out.dropped and not out.success


def test_mpc_cov_done_agrees_with_the_offline_stop_rule():
    """`CovarianceAwareMPC.done`, called step by step, stops where `tuning.stop_step` says."""
    from hapticpose.control.tuning import stop_step

    rng = np.random.default_rng(4)
    goal = np.array([2.0, -1.0])
    t = np.arange(40)[:, None]
    mean = np.zeros((40, 3))
    mean[:, :2] = goal + (8.0 * np.exp(-t / 6.0) + 0.3) * rng.standard_normal((40, 2))
    cov = np.tile(np.diag([3.0, 3.0, 1e-3]), (40, 1, 1)) * (1.0 + 0.2 * rng.random((40, 1, 1)))
    for cfg in (MPCCovConfig(samples=10), MPCCovConfig(samples=10, stop_mean_mm=1.0,
                                                       patience=5, region_margin_mm=0.0)):
        ctrl = CovarianceAwareMPC(LinearToyModel(), cfg, LOW, HIGH)
        ctrl.reset(goal)
        stops = [ctrl.done(mean[i], cov[i]) for i in range(40)]
        first = stops.index(True) if any(stops) else None
        assert first == stop_step(cfg.stop_rule, mean, cov, goal)
        assert first is not None
