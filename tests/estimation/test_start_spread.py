"""The start-spread factor: it carries a calibration fitted on episodes that started close
together to a population of grasps that start farther apart, and is 1 where nothing differs."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from conftest import FakeModels  # noqa: E402
from reference import make_synthetic  # noqa: E402

from hapticpose.data.episode import Episode  # noqa: E402
from hapticpose.estimation.calibration import CalibrationConfig, fit_calibration  # noqa: E402
from hapticpose.estimation.metrics import position_coverage95  # noqa: E402
from hapticpose.estimation.registry import make_estimator  # noqa: E402
from hapticpose.estimation.start_spread import (  # noqa: E402
    MIN_EPISODES,
    StartSpread,
    spread_factor,
)


def _rows(rng, starts, beta, white_sd=1.0, T=50):
    """(E, T) normalised errors α + β d + white noise, one row per episode starting at d."""
    n = 0.2 + beta * starts[:, None] + rng.normal(0.0, white_sd, (starts.size, T))
    return n, np.ones_like(n, dtype=bool)


def test_factor_matches_the_population_moment_it_predicts():
    rng = np.random.default_rng(0)
    beta, white = 0.4, 1.0
    narrow = rng.normal(0.0, 1.0, 300)    # enough episodes that the fitted β is near β
    pop = StartSpread(np.column_stack([rng.normal(0.0, 3.0, 4000), np.zeros(4000),
                                       np.zeros(4000)]), np.full(4000, 50.0))
    n, valid = _rows(rng, narrow, beta, white)
    factor, report = spread_factor(n, valid, narrow + pop.center[0], 0, pop)
    # E[(α + β d)² + white²] on the population over the same on the calibration episodes
    d_cal = narrow
    expected = (white ** 2 + np.mean((0.2 + beta * (pop.starts[:, 0] - pop.center[0])) ** 2)) \
        / (white ** 2 + np.mean((0.2 + beta * d_cal) ** 2))
    assert report["beta"] == pytest.approx(beta, abs=0.03)
    assert factor == pytest.approx(expected, rel=0.05)
    assert factor > 1.8


def test_factor_is_one_where_nothing_differs():
    rng = np.random.default_rng(1)
    starts = rng.normal(0.0, 2.0, 12)
    n, valid = _rows(rng, starts, 0.5)
    same = StartSpread(np.column_stack([starts, np.zeros(12), np.zeros(12)]), np.full(12, 50.0))
    factor, _ = spread_factor(n, valid, starts, 0, same)
    assert factor == pytest.approx(1.0, abs=1e-9)
    # a start that never varies (θ of a cylinder, relative to its first row) explains nothing
    factor, report = spread_factor(n, valid, np.zeros(12), 2, same)
    assert factor == pytest.approx(1.0, abs=1e-9) and report["beta"] == 0.0
    # too few episodes to regress on: no factor
    factor, report = spread_factor(n[:MIN_EPISODES - 1], valid[:MIN_EPISODES - 1],
                                   starts[:MIN_EPISODES - 1], 0, same)
    assert factor == 1.0 and "beta" not in report


def test_population_centre_wraps_theta_and_bad_input_is_refused():
    theta = np.array([np.pi - 0.1, -np.pi + 0.1, np.pi - 0.05, -np.pi + 0.05])
    spread = StartSpread(np.column_stack([np.zeros(4), np.zeros(4), theta]), np.ones(4))
    assert abs(abs(spread.center[2]) - np.pi) < 1e-9
    assert np.all(np.abs(spread.deviation(theta, 2)) <= 0.1 + 1e-9)
    with pytest.raises(ValueError, match="starts"):
        StartSpread(np.zeros((3, 2)), np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        StartSpread(np.array([[np.nan, 0.0, 0.0]]), np.ones(1))
    with pytest.raises(ValueError, match="no labelled"):
        StartSpread.of([])


def _offset_episodes(n, start_sd_mm, seed):
    """Episodes whose observation model cannot see where in the grasp the object started: the
    true pose is shifted by a start offset d per episode, the measurements are not."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        syn = make_synthetic(200, rng, fraction=0.6, tau_s=2.0)
        d = np.array([*rng.normal(0.0, start_sd_mm, 2), 0.0])
        odo = np.vstack([np.zeros(3), np.cumsum(syn.delta, axis=0)])
        eps.append(Episode(name="synthetic", object="synthetic", time=syn.time,
                           features=np.hstack([syn.z, odo]),
                           action=np.zeros((len(syn.time), 2)), pose=syn.s + d))
    return eps, syn


def _position_coverage(models, episodes):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        est = make_estimator("smoother", models, seed=0)
        trajs = [est.estimate(ep) for ep in episodes]
    return position_coverage95(np.concatenate([t.mean for t in trajs]),
                               np.concatenate([t.cov for t in trajs]),
                               np.concatenate([ep.pose for ep in episodes]))


def test_calibration_on_close_starts_holds_on_the_population_with_the_factor():
    calibration_eps, syn = _offset_episodes(24, 2.0, seed=5)
    population = _offset_episodes(120, 6.0, seed=6)[0] + calibration_eps
    held_out = _offset_episodes(24, 6.0, seed=7)[0]
    models = FakeModels(syn.R[0], syn.Q[0])
    cfg = CalibrationConfig(seed=3)
    coverage = {}
    for tag, pop in (("without", None), ("with", population)):
        models.calibration = fit_calibration(models, calibration_eps, cfg=cfg, population=pop)
        coverage[tag] = _position_coverage(models, held_out)
    cal = models.calibration
    assert cal["start_population"]["episodes"] == len(population)
    factors = [a["factor"] for a in cal["validation"]["smoother"]["residual_scale"]
               ["start_spread"][:2]]
    assert min(factors) > 1.5, factors
    assert coverage["without"] < 0.85, coverage
    assert 0.90 <= coverage["with"] <= 0.99, coverage
