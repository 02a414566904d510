"""Choosing MPC-cov's stop rule on stop-free runs: the offline scorer picks what would work."""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.control.runner import ReachOutcome
from hapticpose.control.tuning import StopRule, choose_stop_rule, outcome_under, rule_grid


def _run(end: str, seed: int) -> ReachOutcome:
    """The truth reaches the goal by step 10 and stays; after step 25 it drifts away 0.5 mm a
    step (pushing on past the goal); the belief follows the truth with a fixed 3 mm² per axis."""
    rng = np.random.default_rng(seed)
    goal = np.array([5.0, 120.0])
    t = np.arange(50)
    start = goal + np.array([10.0, 0.0])
    truth = np.zeros((50, 3))
    truth[:, :2] = goal + (start - goal) * np.clip(1 - t / 10, 0, 1)[:, None]
    truth[25:, 0] += 0.5 * (t[25:] - 24)
    mean = truth + np.c_[0.3 * rng.standard_normal((50, 2)), np.zeros(50)]
    cov = np.tile(np.diag([3.0, 3.0, 1e-3]), (50, 1, 1))
    return ReachOutcome(goal_mm=goal, true_pose=truth, mean=mean, cov=cov,
                        actions=np.zeros((49, 2)), end=end, ms_per_step=1.0)


def test_a_stalling_rule_beats_pushing_on():
    runs = [_run("budget", 0), _run("load", 1)]
    eager = StopRule(stop_mean_mm=2.0, patience=3)
    never = StopRule(stop_mean_mm=0.0)          # the mean is never exactly on the goal
    assert outcome_under(eager, runs[1])[:2] == (True, False)
    assert outcome_under(never, runs[1])[:2] == (False, True)     # dropped at the end
    assert outcome_under(never, runs[0])[0] is False               # drifted 13 mm off
    best, rows = choose_stop_rule(runs, [never, eager])
    assert best == eager
    assert [r["success_rate"] for r in rows] == [0.0, 1.0]


def test_rule_grid_is_the_product():
    grid = rule_grid(stop_mean_mm=(1.0, 2.0), patience=(2, 3, 4))
    assert len(grid) == 6 and {g.patience for g in grid} == {2, 3, 4}
    assert all(g.tolerance_mm == 4.0 for g in grid)
    with pytest.raises(ValueError):
        choose_stop_rule([], grid)


def test_pooled_tables_choose_as_one_table_of_all_the_runs():
    """Scoring two groups of runs apart and pooling the tables picks what scoring them together
    picks, with the same pooled figures."""
    from hapticpose.control.tuning import pool_scored_rows, rule_of

    runs_a = [_run("budget", 0), _run("load", 1), _run("budget", 2)]
    runs_b = [_run("load", 3)]
    grid = rule_grid(stop_mean_mm=(0.0, 2.0), patience=(2, 30))
    together, rows = choose_stop_rule(runs_a + runs_b, grid)
    pooled, prow = pool_scored_rows([(choose_stop_rule(runs_a, grid)[1], 3),
                                     (choose_stop_rule(runs_b, grid)[1], 1)])
    assert rule_of(pooled) == together
    for r, p in zip(rows, prow, strict=True):
        assert p["success_rate"] == pytest.approx(r["success_rate"])
        assert p["drops"] == r["drops"]
        assert p["goal_error_mm"] == pytest.approx(r["goal_error_mm"])
    with pytest.raises(ValueError):
        pool_scored_rows([(rows, 4), (rows[:2], 1)])


def test_temperatures_are_chosen_with_the_rule():
    """Rows of runs made at two temperatures pool per (temperature, rule): the temperature whose
    runs succeed is chosen with its rule, and tables of other grids are refused."""
    from hapticpose.control.tuning import best_scored_row, pool_scored_rows, rule_of

    grid = rule_grid(stop_mean_mm=(0.0, 2.0), patience=(2, 30))
    reaching = [_run("budget", 0), _run("load", 1)]
    pushing = [_run("load", 2), _run("load", 3)]
    for r in pushing:             # never near the goal: no rule can save these
        r.true_pose[:, 0] += 20.0
        r.mean[:, 0] += 20.0
    set_a = choose_stop_rule(reaching, grid, temperature=0.5)[1] + \
        choose_stop_rule(pushing, grid, temperature=0.1)[1]
    set_b = choose_stop_rule(reaching[:1], grid, temperature=0.5)[1] + \
        choose_stop_rule(pushing[:1], grid, temperature=0.1)[1]
    best, rows = pool_scored_rows([(set_a, 2), (set_b, 1)])
    assert best["temperature"] == 0.5 and best["success_rate"] == 1.0
    assert rule_of(best) == rule_of(best_scored_row(set_a))
    assert len(rows) == 2 * len(grid)
    assert {r["temperature"] for r in rows if r["success_rate"] == 0.0} >= {0.1}
    with pytest.raises(ValueError, match="different grids"):
        pool_scored_rows([(set_a, 2), (choose_stop_rule(reaching, grid)[1], 1)])


def test_the_stop_rule_defaults_are_mpc_covs():
    from hapticpose.control.mpc_cov import MPCCovConfig

    assert MPCCovConfig().stop_rule == StopRule()
