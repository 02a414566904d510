"""Goal sampling from the data's workspace, the load band, the HS signs and the summary JSON."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hapticpose.control.haptic_servo import servo_signs
from hapticpose.control.reach import feature_band
from hapticpose.control.runner import GoalSampler, ReachError, summarize_outcomes
from hapticpose.data.episode import Episode
from tests.control.toy import ToyFilter, ToyHand


def _episode(i: int, path: np.ndarray, end: str = "ok", loads=(-80.0, 80.0)) -> Episode:
    n = len(path)
    feats = np.zeros((n, 6))
    feats[:, 2], feats[:, 3] = loads
    pose = np.column_stack([path, np.zeros(n)])
    act = np.zeros((n, 2))
    act[:-1, 0] = np.diff(path[:, 0]) / 100 + np.diff(path[:, 1]) / 100
    act[:-1, 1] = -np.diff(path[:, 0]) / 100 + np.diff(path[:, 1]) / 100
    return Episode(name=f"e{i}", object="toy", time=np.arange(n) * 0.1, features=feats,
                   action=act, pose=pose, end_reason=end)


def test_goals_come_from_the_data_and_skip_falling_rows():
    rng = np.random.default_rng(0)
    eps = []
    for i in range(5):
        line = np.column_stack([np.linspace(0, 12, 40), np.zeros(40)])
        fall = np.column_stack([np.full(10, 12.0), -np.linspace(5, 60, 10)])   # falling away
        eps.append(_episode(i, np.vstack([line, fall]), end="drop"))
    sampler = GoalSampler.from_episodes(eps, goal_min_mm=6.0, goal_max_mm=15.0)
    for _ in range(50):
        g = sampler.sample(np.array([0.0, 0.0]), rng)
        assert 6.0 - 1e-9 <= np.hypot(*g) <= 15.0 + 1e-9
        assert abs(g[1]) < 1e-9            # never a point of the fall
    with pytest.raises(ReachError):
        GoalSampler.from_episodes([_episode(0, np.zeros((30, 2)))])


def test_goals_need_the_support_of_several_episodes():
    rng = np.random.default_rng(1)
    eps = [_episode(i, np.column_stack([np.linspace(0, 8, 30), np.zeros(30)])) for i in range(3)]
    # one lone episode that wandered to y = 10 mm: its end is not covered workspace
    eps.append(_episode(3, np.column_stack([np.zeros(30), np.linspace(0, 10, 30)])))
    sampler = GoalSampler.from_episodes(eps, goal_min_mm=6.0, goal_max_mm=15.0)
    assert sampler.support(np.array([7.0, 0.0])) == 3
    assert sampler.support(np.array([0.0, 9.0])) == 1
    for _ in range(40):
        g = sampler.sample(np.zeros(2), rng)
        assert abs(g[1]) < 1e-9 and g[0] >= 6.0 - 1e-9       # never the lone episode's end
    loose = GoalSampler.from_episodes(eps, goal_min_mm=6.0, goal_max_mm=15.0, min_episodes=1)
    assert any(loose.sample(np.zeros(2), rng)[1] > 5.0 for _ in range(80))


def test_feature_band_is_the_held_loads():
    eps = [_episode(0, np.zeros((50, 2)), loads=(-90.0, 70.0)),
           _episode(1, np.zeros((50, 2)), end="load", loads=(-60.0, 110.0))]
    low, high = feature_band(eps)
    assert np.isinf(low[[0, 1, 4, 5]]).all() and np.isinf(high[[0, 1, 4, 5]]).all()
    assert -90.0 <= low[2] <= high[2] <= -60.0 and 70.0 <= low[3] <= high[3] <= 110.0


def test_servo_signs_from_data():
    rng = np.random.default_rng(1)

    def ep(jac):
        act = rng.uniform(-0.015, 0.02, (60, 2))
        pose = np.zeros((60, 3))
        pose[1:, :2] = np.cumsum(act[:-1] @ np.asarray(jac).T, axis=0)
        return Episode(name="j", object="toy", time=np.arange(60) * 0.1,
                       features=np.zeros((60, 6)), action=act, pose=pose)

    assert servo_signs([ep([[100, -100], [100, 100]])]) == (1.0, 1.0)     # the paper's frame
    assert servo_signs([ep([[100, -100], [-100, -100]])]) == (1.0, -1.0)  # y mirrored (the sim)


def test_summary_has_the_design_keys():
    from hapticpose.control.haptic_servo import HapticServo, ServoConfig
    from hapticpose.control.runner import run_reach
    from hapticpose.drivers.base import Hand

    outs = [run_reach(ToyHand(), HapticServo(ServoConfig(), Hand.action_low, Hand.action_high),
                      ToyFilter(), np.array([g, 0.0]), max_steps=100) for g in (5.0, 8.0)]
    js = summarize_outcomes("hs", outs)
    for key in ("controller", "goals", "success_rate", "goal_error_mm", "path_length_mm",
                "ms_per_step"):
        assert key in js
    assert js["goals"] == 2 and set(js["goal_error_mm"]) == {"mean", "std"}
    assert js["success_rate"] == 1.0
    # one record per reach, in goal order, agreeing with the pooled figures
    assert [r["goal_mm"] for r in js["reaches"]] == [[5.0, 0.0], [8.0, 0.0]]
    assert np.mean([r["goal_error_mm"] for r in js["reaches"]]) == \
        pytest.approx(js["goal_error_mm"]["mean"])
    assert all(r["success"] and r["end"] in js["ends"] for r in js["reaches"])
    json.dumps(js)                                    # plain JSON types
    for o in outs:   # a path is at least the straight line it covered, and no wild detour
        straight = np.hypot(*(o.true_pose[-1, :2] - o.true_pose[0, :2]))
        assert straight - 1e-9 <= o.path_length_mm <= 2.0 * o.start_error_mm


def test_reach_records_its_feature_rows_and_the_time_at_the_load_band():
    from hapticpose.control.haptic_servo import HapticServo, ServoConfig
    from hapticpose.control.runner import ReachOutcome, load_band_share, run_reach
    from hapticpose.drivers.base import Hand

    out = run_reach(ToyHand(), HapticServo(ServoConfig(), Hand.action_low, Hand.action_high),
                    ToyFilter(), np.array([5.0, 0.0]), max_steps=100)
    assert out.features.shape == (len(out.true_pose), 6)       # the grasp's row, then each step
    low, high = np.array([-100.0, -50.0]), np.array([100.0, 150.0])   # edges: ±20 / 20 wide
    rows = np.zeros((10, 6))
    rows[:, 3] = 50.0
    rows[1, 2] = -85.0      # within a tenth of the width of the low edge of L1
    rows[2, 3] = 135.0      # ... of the high edge of L2
    rows[3, 2] = 300.0      # beyond the band
    rows[4, 2] = -79.0      # inside, just clear of the edge
    assert load_band_share(rows, low, high) == pytest.approx(0.3)
    assert load_band_share(np.zeros((0, 6)), low, high) == 0.0
    with pytest.raises(ValueError, match=r"\(T, 6\)"):
        load_band_share(rows[:, :4], low, high)
    # a budget end spent mostly at the band is counted as such; a reach at its middle is not
    stuck = ReachOutcome(goal_mm=np.zeros(2), true_pose=np.zeros((4, 3)), mean=np.zeros((4, 3)),
                         cov=np.tile(np.eye(3), (4, 1, 1)), actions=np.zeros((3, 2)),
                         end="budget", ms_per_step=1.0,
                         features=np.tile([0, 0, 95.0, 50.0, 0, 0], (4, 1)))
    free = dataclasses.replace(stuck, features=np.tile([0, 0, 0.0, 50.0, 0, 0], (4, 1)))
    js = summarize_outcomes("mpc-cov", [stuck, free], load_band=(low, high))
    assert [r["load_band_share"] for r in js["reaches"]] == [1.0, 0.0]
    assert js["budget_at_load_band"] == 1
    assert "budget_at_load_band" not in summarize_outcomes("mpc-cov", [stuck])


def test_only_some_goals_replays_those_goals_of_the_full_run():
    """Goals outside ``only`` are still drawn, so each replayed goal and hand is the full run's."""
    from hapticpose.control.haptic_servo import HapticServo, ServoConfig
    from hapticpose.control.runner import run_reaches
    from hapticpose.drivers.base import Hand

    eps = [_episode(i, np.column_stack([np.linspace(0, 12, 40), np.linspace(0, 4 * i, 40)]))
           for i in range(4)]
    sampler = GoalSampler.from_episodes(eps, goal_min_mm=6.0, goal_max_mm=15.0, min_episodes=1)

    def run(**kw):
        return run_reaches(lambda i: ToyHand(start_mm=(0.0, i), noise_mm=0.2, seed=i),
                           lambda hand: HapticServo(ServoConfig(), Hand.action_low,
                                                    Hand.action_high),
                           ToyFilter(), sampler, 5, seed=3, max_steps=40, **kw)

    full, some = run(), run(only={1, 3})
    assert len(some) == 2
    for got, want in zip(some, (full[1], full[3]), strict=True):
        np.testing.assert_array_equal(got.goal_mm, want.goal_mm)
        np.testing.assert_array_equal(got.true_pose, want.true_pose)
    assert not np.array_equal(full[1].goal_mm, full[0].goal_mm)
