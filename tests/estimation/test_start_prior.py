"""The start prior: its fit, its file form, and every estimator starting from it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import FakeModels, episode_from_synthetic
from reference import make_synthetic

from hapticpose.data.episode import Episode
from hapticpose.estimation.calibration import CalibrationConfig, fit_calibration
from hapticpose.estimation.learned.components import ModelFileError
from hapticpose.estimation.models import _checked_extra
from hapticpose.estimation.registry import make_estimator
from hapticpose.estimation.start_prior import (
    StartPrior,
    StartPriorError,
    cross_fitted_priors,
    fit_start_prior,
    start_prior_of,
)

FLOOR = (0.5, 0.5, 0.01)


def _episodes(n: int, rng: np.random.Generator, informative: bool, T: int = 12) -> list[Episode]:
    """Episodes whose start x is told by the mean of feature 2 over the first 3 rows (or not)."""
    eps = []
    for i in range(n):
        start = np.array([rng.normal(0.0, 3.0), rng.normal(0.0, 2.0), 0.0])
        f = rng.normal(0.0, 1.0, (T, 6))
        if informative:  # row 0 alone is noisy; rows 0..2 together tell x
            f[:3, 2] = start[0] / 3.0 + rng.normal(0.0, 0.6, 3)
        pose = np.repeat(start[None], T, axis=0)
        eps.append(Episode(name=f"e{i}", object="o", time=0.1 * np.arange(T), features=f,
                           action=np.zeros((T, 2)), pose=pose))
    return eps


def test_the_fit_finds_the_rows_that_tell_the_start_and_its_error():
    rng = np.random.default_rng(0)
    prior, report = fit_start_prior(_episodes(120, rng, True), floor_sigma=FLOOR)
    assert prior.rows == 3 and np.isfinite(prior.ridge)
    # x from the mean of three rows of σ 0.6 (× 3 mm per unit): about 1.04 mm; y untold
    assert 0.8 < np.sqrt(prior.variance[0]) < 1.4
    assert 1.6 < np.sqrt(prior.variance[1]) < 2.4
    assert prior.variance[2] == pytest.approx(FLOOR[2] ** 2)   # θ starts at 0: the floor
    test = _episodes(60, np.random.default_rng(1), True)
    err = np.array([prior.predict(ep.features)[0] - ep.pose[0] for ep in test])
    assert np.sqrt(np.mean(err[:, 0] ** 2)) < 1.4
    chosen = report["chosen"]
    assert chosen == {"rows": 3, "ridge": prior.ridge}
    assert len(report["candidates"]) == 15


def test_uninformative_rows_give_the_population_prior():
    prior, _ = fit_start_prior(_episodes(120, np.random.default_rng(2), False),
                               floor_sigma=FLOOR)
    assert not np.isfinite(prior.ridge)          # the intercept alone held out best
    np.testing.assert_array_equal(np.asarray(prior.weights), 0.0)
    assert 2.5 < np.sqrt(prior.variance[0]) < 3.5


def test_only_the_feature_sets_columns_are_read():
    eps = _episodes(120, np.random.default_rng(2), True)
    # feature set 4 (the angles, columns 0 and 1) cannot see column 2, which tells the start
    prior, report = fit_start_prior(eps, floor_sigma=FLOOR, columns=(0, 1))
    assert prior.columns == (0, 1) and np.asarray(prior.weights).shape == (3, 2)
    assert np.sqrt(prior.variance[0]) > 2.5
    f = eps[0].features.copy()
    before = prior.predict(f)
    f[:, 2:] = np.nan                              # columns it does not read: no matter
    np.testing.assert_allclose(prior.predict(f)[0], before[0])
    with pytest.raises(StartPriorError, match="columns"):
        StartPrior.from_dict(dict(prior.to_dict(), columns=[0, 0]))


def test_too_few_episodes_is_a_clear_error():
    with pytest.raises(StartPriorError, match="at least 10 labelled episodes, got 9"):
        fit_start_prior(_episodes(9, np.random.default_rng(0), True), floor_sigma=FLOOR)


def test_predict_never_reads_a_bad_or_missing_first_row():
    prior, _ = fit_start_prior(_episodes(40, np.random.default_rng(3), True), floor_sigma=FLOOR)
    f = _episodes(1, np.random.default_rng(4), True)[0].features
    assert prior.predict(f[:prior.rows - 1]) is None
    bad = f.copy()
    bad[1, 0] = np.nan
    assert prior.predict(bad) is None
    gated = np.zeros(len(f), dtype=bool)
    gated[prior.rows - 1] = True
    assert prior.predict(f, gated) is None
    gated[:] = False
    gated[prior.rows] = True                      # after the rows it reads: no matter
    mean, cov = prior.predict(f, gated)
    np.testing.assert_allclose(np.diag(cov), prior.variance)
    with pytest.raises(ValueError, match=r"\(T, 6\)"):
        prior.predict(f[:, :5])


def test_file_form_round_trip_and_one_line_errors(tmp_path):
    prior, _ = fit_start_prior(_episodes(40, np.random.default_rng(5), True), floor_sigma=FLOOR)
    back = StartPrior.from_dict(prior.to_dict())
    assert back == prior
    flat, _ = fit_start_prior(_episodes(40, np.random.default_rng(6), False), floor_sigma=FLOOR)
    assert flat.to_dict()["ridge"] is None and StartPrior.from_dict(flat.to_dict()) == flat
    broken = dict(prior.to_dict(), variance=[1.0, -1.0, 1.0])
    with pytest.raises(StartPriorError, match="variance must be > 0"):
        StartPrior.from_dict(broken)
    with pytest.raises(StartPriorError, match="expected the keys"):
        StartPrior.from_dict({"rows": 3})
    with pytest.raises(ModelFileError, match=r"calibration\.json: start prior: weights"):
        _checked_extra({"start_prior": dict(prior.to_dict(), weights=[[1.0]])},
                       tmp_path / "calibration.json")


def test_cross_fitted_priors_hold_each_population_episode_out():
    eps = _episodes(40, np.random.default_rng(7), True)
    prior, _ = fit_start_prior(eps, floor_sigma=FLOOR)
    new = _episodes(3, np.random.default_rng(8), True)
    priors = cross_fitted_priors(prior, eps, eps[:5] + new)
    for ep in new:                                # not fitted on: the prior's own prediction
        np.testing.assert_allclose(priors[ep.content_hash][0], prior.predict(ep.features)[0])
    for ep in eps[:5]:                            # fitted on: a fit without its fold
        assert not np.allclose(priors[ep.content_hash][0], prior.predict(ep.features)[0])
        np.testing.assert_allclose(priors[ep.content_hash][1], prior.variance)
    # held out, the errors are those the prior's variance was measured on
    every = cross_fitted_priors(prior, eps, eps)
    held = np.array([every[ep.content_hash][0] - ep.pose[0] for ep in eps])
    assert np.mean(held[:, 0] ** 2) == pytest.approx(prior.variance[0], rel=1e-9)


def _prior_models(syn, rows: int, sigma: float, offset: float = 0.0) -> FakeModels:
    """Fake models whose start prior reads the true start pose from the measurement columns."""
    models = FakeModels(syn.R[0], syn.Q[0])
    # features[:, 0:3] are the measurements z = s + d + v: their mean over the first rows,
    # minus the truth's, is what this hand-made prior gets wrong
    models.calibration = {"start_prior": StartPrior(
        rows=rows, columns=(0, 1, 2, 3, 4, 5), feature_mean=(0.0,) * 6, feature_scale=(1.0,) * 6,
        weights=((1.0, 0, 0, 0, 0, 0), (0, 1.0, 0, 0, 0, 0), (0, 0, 1.0, 0, 0, 0)),
        intercept=(offset, 0.0, 0.0), variance=(sigma ** 2, sigma ** 2, 1e-4),
        ridge=1.0).to_dict()}
    return models


@pytest.mark.parametrize("name", ["pf", "fixed-lag", "ukf"])
@pytest.mark.parametrize("rows", [1, 4])
def test_online_steps_and_the_batch_path_agree_with_a_start_prior(name, rows):
    syn = make_synthetic(80, np.random.default_rng(11), fraction=0.9, tau_s=10.0)
    ep = episode_from_synthetic(syn)
    models = _prior_models(syn, rows, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # no fitted calibration: structural defaults
        batch = make_estimator(name, models, seed=3).estimate(ep)
        online = make_estimator(name, models, seed=3).estimate_online(ep)
        off = make_estimator(name, models, seed=3, use_start_prior=False).estimate(ep)
    np.testing.assert_allclose(batch.mean, online.mean, atol=1e-6)
    np.testing.assert_allclose(batch.cov, online.cov, rtol=1e-5, atol=1e-9)
    # the rows before the prior is known are the plain filter's; from it on they differ
    np.testing.assert_allclose(batch.mean[:rows - 1], off.mean[:rows - 1], atol=1e-9)
    assert not np.allclose(batch.mean[rows - 1:rows + 5], off.mean[rows - 1:rows + 5])


@pytest.mark.parametrize("name", ["pf", "fixed-lag", "ukf", "smoother"])
def test_a_good_start_prior_helps_a_wrong_one_hurts_and_a_gated_first_row_is_not_read(name):
    syn = make_synthetic(60, np.random.default_rng(12), fraction=0.9, tau_s=10.0)
    ep = episode_from_synthetic(syn)

    def first_error(models, episode=ep, **kw):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            traj = make_estimator(name, models, seed=3, **kw).estimate(episode)
        return float(np.linalg.norm(traj.mean[3, :2] - episode.pose[3, :2])), traj

    plain, off = first_error(_prior_models(syn, 3, 0.3), use_start_prior=False)
    # the measurements' mean over three rows sits near the start: a tight prior there helps
    good, _ = first_error(_prior_models(syn, 3, 0.3))
    assert good < plain
    wrong, traj = first_error(_prior_models(syn, 3, 0.3, offset=15.0))
    assert wrong > plain + 5.0
    assert np.isfinite(traj.cov).all()
    bad = ep.features.copy()
    bad[1, 0] = np.nan                            # a glitch inside the rows the prior reads
    glitched = Episode(name="g", object="synthetic", time=ep.time, features=bad,
                       action=ep.action, pose=ep.pose)
    _, with_prior = first_error(_prior_models(syn, 3, 0.3, offset=15.0), glitched)
    _, without = first_error(_prior_models(syn, 3, 0.3), glitched, use_start_prior=False)
    np.testing.assert_allclose(with_prior.mean, without.mean, atol=1e-9)


def test_calibration_fits_the_start_prior_and_the_set_carries_it():
    rng = np.random.default_rng(13)
    syns = [make_synthetic(40, rng, fraction=0.8, tau_s=5.0) for _ in range(24)]
    eps = [episode_from_synthetic(s) for s in syns]
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    cfg = CalibrationConfig(refit_iterations=0, iterations=3, seed=3, lookahead=False)
    cal = fit_calibration(models, eps, cfg=cfg)
    prior = StartPrior.from_dict(cal["start_prior"])
    report = cal["validation"]["start_prior"]
    assert report["episodes"] == 24 and report["chosen"]["rows"] == prior.rows
    models.calibration = cal
    assert start_prior_of(models) == prior
    off = fit_calibration(models, eps, cfg=CalibrationConfig(
        refit_iterations=0, iterations=3, seed=3, lookahead=False, start_prior=False))
    assert off["start_prior"] is None and "start_prior" not in off["validation"]
    few = fit_calibration(models, eps[:6], cfg=cfg)
    assert few["start_prior"] is None
    assert "at least 10" in few["validation"]["start_prior"]["skipped"]


def test_the_gate_keeps_an_axis_the_prior_helps_and_drops_one_it_pulls_off():
    from hapticpose.estimation.calibration import choose_start_prior_axes
    from hapticpose.estimation.calibration_surrogate import stacked_arrays, with_start_priors

    rng = np.random.default_rng(14)
    syns = [make_synthetic(30, rng, fraction=0.8, tau_s=5.0) for _ in range(16)]
    eps = [episode_from_synthetic(s) for s in syns]
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    cfg = CalibrationConfig(refit_iterations=0, iterations=4, seed=3)
    plain = stacked_arrays(models, eps, (False, True), (0.5, 0.5, 0.01))
    # y: the true start, tight; x: 6 mm off with the same confidence; θ: the true start
    priors = {ep.content_hash: (ep.pose[0] + np.array([6.0, 0.0, 0.0]),
                                np.array([0.1, 0.1, 1e-4])) for ep in eps}
    hashes = [ep.content_hash for ep in eps]
    axes, report = choose_start_prior_axes(plain, with_start_priors(plain, hashes, priors), cfg,
                                           np.random.default_rng(0))
    assert axes[:2] == [False, True], report
    assert report[1]["gain_per_step"] > report[1]["se_per_step"] > 0
    assert report[0]["gain_per_step"] < 0
    kept = with_start_priors(plain, hashes, priors, axes)
    assert not kept.prior[plain.axis == 0].any() and kept.prior[(plain.axis == 1)
                                                                & ~plain.glance].all()
    assert not kept.prior[plain.glance].any()      # the glance rows keep the glance
