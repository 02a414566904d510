"""The calibration: its surrogate is the estimators' exact model, it recovers known parameters,
the fitted smoother beats the filter where the answer is known, and it lives in the model set."""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from conftest import FakeModels, episode_from_synthetic  # noqa: E402
from reference import kalman_rts, make_synthetic  # noqa: E402

from hapticpose.estimation.calibration import (  # noqa: E402
    CalibrationConfig,
    CalibrationError,
    choose_lookahead,
    fit_calibration,
    shortest_within_one_se,
    student_nu_mle,
)
from hapticpose.estimation.calibration_surrogate import (  # noqa: E402
    kalman_rows,
    row_log_likelihood,
    stacked_arrays,
)
from hapticpose.estimation.fusion import FusionConfig, fusion_config_for  # noqa: E402
from hapticpose.estimation.metrics import nees, position_rmse_mm  # noqa: E402
from hapticpose.estimation.registry import make_estimator  # noqa: E402

FAST = CalibrationConfig(refit_iterations=0, seed=3)


class ScaledFakeModels(FakeModels):
    """FakeModels whose critic and motion covariances are off by known factors (what the
    calibration must find), carrying a calibration like a ModelSet."""

    def __init__(self, R, Q, m_true: float, q_true: float):
        super().__init__(np.asarray(R) / m_true, np.asarray(Q) / q_true)
        self.calibration = None


def _episodes(n, T, seed, **kw):
    rng = np.random.default_rng(seed)
    syns = [make_synthetic(T, rng, **kw) for _ in range(n)]
    return syns, [episode_from_synthetic(s) for s in syns]


@pytest.mark.parametrize("constant_fraction", [0.0, 0.2])
def test_surrogate_equals_independent_kalman_and_rts(constant_fraction):
    syns, eps = _episodes(1, 60, 0, fraction=0.6, tau_s=4.0, constant_fraction=constant_fraction)
    syn = syns[0]
    models = FakeModels(syn.R[0], syn.Q[0])
    arrays = stacked_arrays(models, eps, (False,), FusionConfig().glance_sigma)
    rc = max(constant_fraction, 1e-6)        # the surrogate keeps a (tiny) constant state
    params = np.array([[1.0, 1.0, 0.6, rc, 4.0]] * 3)[None]
    syn.constant_fraction = rc
    xf, Pf, xs, Ps = kalman_rts(syn)
    for smooth, (ref_mean, ref_cov) in ((False, (xf, Pf)), (True, (xs, Ps))):
        mean, var, _, _ = kalman_rows(arrays, params, smooth=smooth)
        for axis in range(3):
            # the 1e8 diffuse prior of s_0 costs a few digits at the first step
            np.testing.assert_allclose(mean[0, axis], ref_mean[:, axis], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(var[0, axis], ref_cov[:, axis, axis], rtol=1e-5)


@pytest.mark.parametrize("smooth", [False, True])
def test_surrogate_rows_do_not_depend_on_the_rows_stacked_beside_them(smooth):
    """Rows of different lengths stacked together (padded to the longest) give each row what
    it gives alone, over its own length: a padded step changes nothing."""
    rng = np.random.default_rng(5)
    syns = [make_synthetic(T, rng, fraction=0.5, tau_s=3.0, constant_fraction=0.2)
            for T in (23, 71, 9, 48)]
    eps = [episode_from_synthetic(s) for s in syns]
    gap = np.array(eps[1].features)
    gap[30:33, :3] = np.nan                          # measurements missing inside a long row
    eps[1] = dataclasses.replace(eps[1], features=gap)
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    modes, sigma = (False, True), FusionConfig().glance_sigma
    params = np.stack([np.array([[m, 1.3, 0.5, 0.2, 3.0]] * 3) for m in (0.7, 1.0, 1.6)])
    together = kalman_rows(stacked_arrays(models, eps, modes, sigma), params, smooth=smooth)
    n_eps = len(eps)
    for e, ep in enumerate(eps):
        alone = kalman_rows(stacked_arrays(models, [ep], modes, sigma), params, smooth=smooth)
        rows = [(axis * len(modes) + k) * n_eps + e for axis in range(3)
                for k in range(len(modes))]
        T = len(ep)
        for got, ref in zip(together[:3], alone[:3], strict=True):
            np.testing.assert_allclose(got[:, rows, :T], ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(together[3][:, rows], alone[3], rtol=1e-12)
        # past its end a row holds its last value (what a step over the padding gives)
        np.testing.assert_array_equal(together[0][:, rows, T:],
                                      np.repeat(together[0][:, rows, T - 1:T],
                                                together[0].shape[2] - T, axis=2))


@pytest.mark.parametrize("smooth", [False, True])
def test_surrogate_layout_is_not_reused_for_other_rows(smooth):
    """The entry layout `kalman_rows` keeps per arrays is rebuilt for a changed copy
    (`dataclasses.replace`) and for a subset: each gives what fresh arrays give."""
    rng = np.random.default_rng(8)
    syns = [make_synthetic(T, rng, fraction=0.5, tau_s=3.0, constant_fraction=0.2)
            for T in (31, 17)]
    eps = [episode_from_synthetic(s) for s in syns]
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    params = np.stack([np.array([[m, 1.3, 0.5, 0.2, 3.0]] * 3) for m in (0.8, 1.4)])
    used = stacked_arrays(models, eps, (False,), FusionConfig().glance_sigma)
    kalman_rows(used, params, smooth=smooth)
    fresh = stacked_arrays(models, eps, (False,), FusionConfig().glance_sigma)
    shifted = dataclasses.replace(used, z=used.z + 2.0)
    expect = kalman_rows(dataclasses.replace(fresh, z=fresh.z + 2.0), params, smooth=smooth)
    for got, ref in zip(kalman_rows(shifted, params, smooth=smooth), expect, strict=True):
        np.testing.assert_array_equal(got, ref)
    rows = used.episode == 1
    for got, ref in zip(kalman_rows(used.subset(rows), params, smooth=smooth),
                        kalman_rows(fresh.subset(rows), params, smooth=smooth), strict=True):
        np.testing.assert_array_equal(got, ref)


def test_surrogate_equals_gtsam_smoother_and_fixed_lag():
    syns, eps = _episodes(1, 80, 1, fraction=0.7, tau_s=3.0, constant_fraction=0.15)
    syn, ep = syns[0], eps[0]
    models = FakeModels(syn.R[0], syn.Q[0])
    p = np.array([[1.5, 2.0, 0.7, 0.15, 3.0], [1.2, 0.7, 0.6, 0.2, 6.0],
                  [2.0, 1.0, 0.8, 0.1, 2.0]])
    fusion = FusionConfig.from_options(
        bias_fraction=tuple(p[:, 2]), bias_constant_fraction=tuple(p[:, 3]),
        bias_tau_s=tuple(p[:, 4]), motion_scale=tuple(p[:, 1]),
        measurement_scale=tuple(p[:, 0]), robust_kernel="none")
    arrays = stacked_arrays(models, [ep], (False,), fusion.glance_sigma)
    models.calibration = {"estimators": {n: {"fusion": fusion.to_dict()}
                                         for n in ("smoother", "fixed-lag")}}
    for name, smooth in (("smoother", True), ("fixed-lag", False)):
        traj = make_estimator(name, models, robust_kernel="none").estimate(ep)
        mean, var, _, _ = kalman_rows(arrays, p[None], smooth=smooth)
        for axis in range(3):
            got = np.unwrap(traj.mean[:, 2]) if axis == 2 else traj.mean[:, axis]
            np.testing.assert_allclose(mean[0, axis], got, rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(var[0, axis], traj.cov[:, axis, axis], rtol=1e-4)


def _heldout_loglik(models, eps, params, smooth):
    arrays = stacked_arrays(models, eps, (False,), FusionConfig().glance_sigma)
    mean, var, _, _ = kalman_rows(arrays, params[None], smooth=smooth)
    return float(row_log_likelihood(arrays, mean, var).sum() / arrays.valid.sum() * 3)


def test_fit_generalises_like_the_truth_and_smoother_beats_filter():
    syns, eps = _episodes(40, 120, 2, fraction=0.6, tau_s=3.0, constant_fraction=0.2)
    train, test = eps[:20], eps[20:]
    # the critic reports a fifth of the true variance, the motion prior an eighth
    models = ScaledFakeModels(syns[0].R[0], syns[0].Q[0], m_true=5.0, q_true=8.0)
    # the truth has a diffuse first pose: so has the fit compared with it
    cal = fit_calibration(models, train, cfg=CalibrationConfig(seed=3, start_prior=False))
    truth = np.array([[5.0, 8.0, 0.6, 0.2, 3.0]] * 3)
    default = np.array([[1.0, 1.0, 0.9, 0.0001, 10.0]] * 3)
    for kind, smooth in (("smoother", True), ("fixed-lag", False)):
        f = cal["estimators"][kind]["fusion"]
        fitted = np.stack([f["measurement_scale"], f["motion_scale"], f["bias_fraction"],
                           f["bias_constant_fraction"], f["bias_tau_s"]], axis=1)
        ll_fit = _heldout_loglik(models, test, fitted, smooth)
        # on episodes it never saw, the fitted calibration is about as good as the true one
        # and far better than the structural defaults
        ll_truth = _heldout_loglik(models, test, truth, smooth)
        ll_default = _heldout_loglik(models, test, default, smooth)
        gap = ll_truth - ll_default     # (the cross-fit inflation costs a little likelihood)
        assert gap > 0.5
        assert ll_fit > ll_default + 0.7 * gap, (kind, ll_fit, ll_truth, ll_default)
    models.calibration = cal
    with warnings.catch_warnings():
        warnings.simplefilter("error")       # calibrated: no UncalibratedWarning
        results = {}
        for name in ("smoother", "fixed-lag", "pf"):
            est = make_estimator(name, models, seed=0)
            trajs = [est.estimate(ep) for ep in test]
            mean = np.concatenate([t.mean for t in trajs])
            cov = np.concatenate([t.cov for t in trajs])
            truth_rows = np.concatenate([ep.pose for ep in test])
            results[name] = (position_rmse_mm(mean, truth_rows),
                             float(np.mean(nees(mean, cov, truth_rows))))
    assert results["smoother"][0] <= min(results["fixed-lag"][0], results["pf"][0]) + 0.05
    for name, (_, n) in results.items():
        assert 1.8 < n < 4.5, (name, results)


def test_uncalibrated_set_warns_and_bad_calibration_is_an_error():
    syns, eps = _episodes(1, 20, 4)
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    with pytest.warns(UserWarning, match="no calibration"):
        fusion_config_for(models, "smoother")
    models.calibration = {"estimators": {"smoother": {"fusion": {"bias_fraction": 2.0}}}}
    with pytest.raises(Exception, match="calibration of 'smoother'"):
        fusion_config_for(models, "smoother")
    with pytest.raises(CalibrationError, match="labelled"):
        fit_calibration(models, [eps[0].__class__(name="x", object="o", time=eps[0].time,
                                                  features=eps[0].features,
                                                  action=eps[0].action)])


def test_student_nu_fits_heavy_tails_and_keeps_gaussian():
    rng = np.random.default_rng(5)
    assert student_nu_mle(rng.standard_normal(20000) ** 2) in (None, 50.0, 100.0)
    nu = student_nu_mle(rng.standard_t(3.0, 20000) ** 2)
    assert nu is not None and 2.0 <= nu <= 5.0


def test_same_seed_same_calibration():
    syns, eps = _episodes(4, 60, 6, fraction=0.5)
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    a = fit_calibration(models, eps, cfg=FAST)
    b = fit_calibration(models, eps, cfg=FAST)
    assert a["estimators"] == b["estimators"]


def test_one_theta_hypothesis_reuses_the_causal_fit(monkeypatch):
    """With K = 1 the hypothesis-corrected rows are the causal fit's own: no third search."""
    import hapticpose.estimation.calibration as calibration

    syns, eps = _episodes(4, 60, 6, fraction=0.5)
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    fits = []
    real_fit_kind = calibration._fit_kind
    monkeypatch.setattr(calibration, "_fit_kind",
                        lambda *a, **k: fits.append(a[1]) or real_fit_kind(*a, **k))
    cal = fit_calibration(models, eps, cfg=FAST)
    assert cal["theta_hypotheses"]["fit"]["prior"] == [1.0]
    assert fits == [False, True]                     # causal, smoother; nothing more
    assert cal["estimators"]["pf-modes"]["fusion"] == cal["estimators"]["pf"]["fusion"]
    assert cal["validation"]["hypotheses"] == {"same_as": "causal"}


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def test_calibration_round_trip_and_calibrate_leaves_dir_untouched(tmp_path, capsys):
    from hapticpose.cli import main
    from hapticpose.estimation.models import ModelSet

    sys.path.insert(0, str(Path(__file__).parents[1] / "models"))
    from synth import synthetic_episodes, train_synthetic_set

    _, models_dir = train_synthetic_set(tmp_path, synthetic_episodes(n=16, rows=40, seed=11),
                                        seed=2)
    ms = ModelSet.load(models_dir)
    assert ms.calibration is not None and set(ms.calibration["estimators"]) >= {
        "pf", "fixed-lag", "ukf", "smoother"}
    # train carries the fit to the starts of every role it learned from, never the test role
    roles = ms.manifest["data"]["roles"]
    made_from = sum(len(roles[r]) for r in ("train", "critic", "validation"))
    assert ms.calibration["start_population"]["episodes"] == made_from
    assert (models_dir / "calibration.json").is_file()
    for name in ("smoother", "pf"):
        assert fusion_config_for(ms, name) == FusionConfig.from_dict(
            ms.calibration["estimators"][name]["fusion"])
    before = _tree_hash(models_dir)
    out = tmp_path / "recal"
    assert main(["calibrate", "--models", str(models_dir), "--data", str(tmp_path / "eps"),
                 "--estimators", "smoother", "--out", str(out)]) == 0
    assert _tree_hash(models_dir) == before
    recal = ModelSet.load(out)
    assert recal.calibration["fitted_on"]["role"].startswith("calibrate")
    assert recal.calibration["start_population"] is None   # the episodes given are the population
    assert "residual_scale" in recal.calibration["estimators"]["smoother"]["fusion"]
    # --role: only the set's own validation episodes, as train fitted them
    assert main(["calibrate", "--models", str(models_dir), "--data", str(tmp_path / "eps"),
                 "--estimators", "smoother", "--role", "validation", "--json",
                 str(tmp_path / "recal_val.json"), "--out", str(tmp_path / "recal_val")]) == 0
    import json

    report = json.loads((tmp_path / "recal_val.json").read_text())
    spread = report["start_spread"]
    # an MLP Γ has θ's own spread: the floor was offered and judged, and the file says
    floor = report["theta_floor"]
    assert set(floor) == {"kept", "gain_per_theta_step", "se_per_theta_step"}
    assert ModelSet.load(tmp_path / "recal_val").theta_floor is floor["kept"]
    assert "θ variance floored at Γ's own θ spread: " + ("kept" if floor["kept"] else
                                                          "not kept") in capsys.readouterr().err
    assert spread["population"] == made_from
    assert set(spread["factors"]) == {"causal", "smoother"}
    assert all(len(f) == 3 and min(f) > 0 for f in spread["factors"].values())
    recal_val = ModelSet.load(tmp_path / "recal_val").calibration
    fitted = recal_val["fitted_on"]
    assert recal_val["start_population"] == ms.calibration["start_population"]
    assert fitted["role"].startswith("validation")
    assert set(fitted["hashes"]) <= set(ms.manifest["data"]["roles"]["validation"])
    assert main(["calibrate", "--models", str(models_dir), "--data", str(tmp_path / "eps"),
                 "--role", "nope", "--out", str(tmp_path / "recal_nope")]) != 0
    # the cross-fit's pooling reaches the fit and its report; an unknown one writes nothing
    assert main(["calibrate", "--models", str(models_dir), "--data", str(tmp_path / "eps"),
                 "--estimators", "smoother", "--crossfit-pooling", "pooled",
                 "--out", str(tmp_path / "recal_pooled")]) == 0
    pooled = ModelSet.load(tmp_path / "recal_pooled").calibration["validation"]
    assert {pooled[k]["residual_scale"]["crossfit_pooling"] for k in ("causal", "smoother")} \
        == {"pooled"}
    assert recal.calibration["validation"]["causal"]["residual_scale"]["crossfit_pooling"] \
        == "episodes"
    assert main(["calibrate", "--models", str(models_dir), "--data", str(tmp_path / "eps"),
                 "--crossfit-pooling", "mean", "--out", str(tmp_path / "recal_mean")]) != 0
    assert not (tmp_path / "recal_mean").exists()
    assert main(["calibrate", "--models", str(models_dir), "--data", str(tmp_path / "eps"),
                 "--out", str(models_dir)]) != 0
    assert _tree_hash(models_dir) == before


def test_train_fits_the_pooled_cross_fit_when_asked(tmp_path):
    from hapticpose.estimation.models import ModelSet

    sys.path.insert(0, str(Path(__file__).parents[1] / "models"))
    from synth import synthetic_episodes, train_synthetic_set

    _, models_dir = train_synthetic_set(tmp_path, synthetic_episodes(n=16, rows=40, seed=11),
                                        seed=2, extra=("--crossfit-pooling", "pooled"))
    report = ModelSet.load(models_dir).calibration["validation"]
    assert {report[k]["residual_scale"]["crossfit_pooling"] for k in ("causal", "smoother")} \
        == {"pooled"}


def test_calibrate_refuses_one_episode_and_notes_too_few_for_the_cross_fit(tmp_path, capsys):
    """One labelled episode is a one-line error and writes nothing; two or three calibrate
    but say that the cross-fit guarding against overconfidence did not run."""
    from hapticpose.cli import main

    sys.path.insert(0, str(Path(__file__).parents[1] / "models"))
    from synth import synthetic_episodes, train_synthetic_set

    _, models_dir = train_synthetic_set(tmp_path, synthetic_episodes(n=16, rows=40, seed=11),
                                        seed=2)
    files = sorted(p for p in (tmp_path / "eps").rglob("*.npz"))
    capsys.readouterr()
    assert main(["calibrate", "--models", str(models_dir), "--data", str(files[0]),
                 "--estimators", "pf", "--out", str(tmp_path / "one")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "at least 2 labelled episodes" in err and "found 1 below" in err
    assert not (tmp_path / "one").exists()
    assert main(["calibrate", "--models", str(models_dir), "--data", *map(str, files[:2]),
                 "--estimators", "pf", "--out", str(tmp_path / "two")]) == 0
    err = capsys.readouterr().err
    assert "too few for the episode-wise cross-fit" in err
    assert "smoother look-ahead: the whole episode (2 episodes (fewer than 4): not judged)" in err


def test_spearman_matches_scipy_with_ties_and_the_ranking_metric_uses_it():
    """The in-house Spearman (no scipy.stats import) equals scipy's, ties included."""
    from scipy.stats import spearmanr

    from hapticpose.estimation.metrics import average_ranks, sigma_error_ranking, spearman

    rng = np.random.default_rng(3)
    a = rng.integers(0, 12, 500).astype(float)          # many ties
    b = a + rng.normal(0, 4, 500)
    assert spearman(a, b) == pytest.approx(spearmanr(a, b).statistic, abs=1e-12)
    assert spearman(b, -b) == pytest.approx(-1.0, abs=1e-12)
    assert np.array_equal(average_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1.0, 3.5, 2.0])
    est = rng.normal(0, 1, (300, 3))
    truth = np.zeros((300, 3))
    cov = np.repeat(np.eye(3)[None], 300, 0) * rng.uniform(0.5, 2, (300, 1, 1))
    rho, _ = sigma_error_ranking(est, cov, truth)
    err = np.linalg.norm(est[:, :2], axis=1)
    sigma = np.sqrt(np.trace(cov[:, :2, :2], axis1=1, axis2=2))
    assert rho == pytest.approx(spearmanr(sigma, err).statistic, abs=1e-12)


def _truncated(arrays, steps):
    """The stacked rows cut after ``steps`` steps (every later measurement and motion unseen)."""
    return dataclasses.replace(arrays, **{k: v[:, :steps] for k, v in arrays.__dict__.items()
                                          if k != "_layouts" and getattr(v, "ndim", 0) == 2})


def test_lookahead_marginal_equals_the_smoother_of_the_rows_up_to_t_plus_L():
    """Step t with a look-ahead of L: the RTS smoother of the row cut after t + L, read at t.
    Rows of different lengths stacked together; L = 0 is the filter, L ≥ T the smoother."""
    syns, eps = _episodes(3, 40, 11, fraction=0.6, tau_s=3.0, constant_fraction=0.2)
    eps[1] = eps[1].slice(0, 29)
    arrays = stacked_arrays(FakeModels(syns[0].R[0], syns[0].Q[0]), eps, (False, True),
                            FusionConfig().glance_sigma)
    params = np.array([[[1.3, 0.8, 0.5, 0.2, 3.0], [0.9, 1.2, 0.6, 0.1, 5.0],
                        [1.0, 1.0, 0.4, 0.3, 2.0]]])
    L = 6
    mean, var, _, _ = kalman_rows(arrays, params, smooth=True, lookahead=L)
    T = arrays.z.shape[1]
    for t in range(T):
        ref_mean, ref_var, _, _ = kalman_rows(_truncated(arrays, min(T, t + L + 1)), params,
                                              smooth=True)
        ok = arrays.valid[:, t]
        np.testing.assert_allclose(mean[0, ok, t], ref_mean[0, ok, t], rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(var[0, ok, t], ref_var[0, ok, t], rtol=1e-7)
    for L, smooth in ((0, False), (T, True)):
        got = kalman_rows(arrays, params, smooth=True, lookahead=L)[:2]
        ref = kalman_rows(arrays, params, smooth=smooth)[:2]
        for g, r in zip(got, ref, strict=True):
            np.testing.assert_allclose(g[:, arrays.valid], r[:, arrays.valid], rtol=1e-9)
    with pytest.raises(ValueError, match="lookahead"):
        kalman_rows(arrays, params, smooth=False, lookahead=3)


def test_lookahead_is_kept_only_where_the_far_future_misleads():
    """On a well-specified model the whole episode is the exact posterior and stays chosen; when
    every episode's measurements drift off late (a bias the model does not have), the rows far
    ahead mislead the early ones and a bounded look-ahead is chosen."""
    syns, eps = _episodes(12, 300, 21, fraction=0.6, tau_s=3.0, constant_fraction=0.2)
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    sigma = FusionConfig().glance_sigma
    params = np.array([[1.0, 1.0, 0.6, 0.2, 3.0]] * 3)
    steps, report = choose_lookahead(stacked_arrays(models, eps, (False,), sigma), params)
    assert steps is None and report["candidates"]
    drift = np.clip(np.arange(300) - 150, 0, None)[:, None] * np.array([0.08, -0.08, 0.002])
    drifted = [dataclasses.replace(ep, features=ep.features
                                   + np.hstack([drift, np.zeros((300, 3))]))
               for ep in eps]
    steps, report = choose_lookahead(stacked_arrays(models, drifted, (False,), sigma), params)
    assert steps is not None and steps < 150
    assert choose_lookahead(stacked_arrays(models, eps[:3], (False,), sigma), params)[0] is None


def test_one_standard_error_rule_keeps_the_most_conservative_candidate_within_noise():
    """The best sum wins unless an earlier (more conservative) candidate is within one standard
    error of the paired differences; noisy differences admit it, consistent ones do not."""
    rng = np.random.default_rng(4)
    base = rng.normal(0.0, 1.0, 10)
    consistent = {"short": base, "long": base + 0.5 + rng.normal(0.0, 0.01, 10)}
    assert shortest_within_one_se(consistent) == ("long", "long")
    noisy = {"short": base, "long": base + 0.5 + 3.0 * np.array([1.0, -1.0] * 5)}
    behind = noisy["long"] - noisy["short"]
    assert behind.sum() > 0          # "long" is still the best, only not by more than noise
    assert behind.sum() <= np.std(behind, ddof=1) * np.sqrt(10)
    assert shortest_within_one_se(noisy) == ("short", "long")
    # a later candidate that is the best by a clear margin is kept over earlier ones
    three = {"a": base - 2.0, "b": base + 0.2, "c": base + 0.2 + rng.normal(0.0, 0.01, 10)}
    assert shortest_within_one_se(three)[0] == "b"
    assert shortest_within_one_se({"only": base}) == ("only", "only")


def test_a_horizon_whose_score_is_not_finite_is_not_kept(monkeypatch):
    """A candidate the log-likelihood cannot score (NaN for an episode) drops out of the choice
    instead of breaking it; the rest are judged as before."""
    import hapticpose.estimation.calibration as calibration

    syns, eps = _episodes(12, 300, 21, fraction=0.6, tau_s=3.0, constant_fraction=0.2)
    models = FakeModels(syns[0].R[0], syns[0].Q[0])
    drift = np.clip(np.arange(300) - 150, 0, None)[:, None] * np.array([0.08, -0.08, 0.002])
    drifted = [dataclasses.replace(ep, features=ep.features
                                   + np.hstack([drift, np.zeros((300, 3))]))
               for ep in eps]
    arrays = stacked_arrays(models, drifted, (False,), FusionConfig().glance_sigma)
    params = np.array([[1.0, 1.0, 0.6, 0.2, 3.0]] * 3)
    steps, report = choose_lookahead(arrays, params)
    assert steps is not None
    real = calibration.episode_log_likelihood
    calls = []

    def broken_for_the_chosen(arrays, mean, var):
        out = real(arrays, mean, var)
        calls.append(None)
        # call 1 scores the whole episode; calls 2.. the candidates in ascending order
        if len(calls) - 2 == sorted(calibration.LOOKAHEAD_STEPS).index(steps):
            out = out.copy()
            out[0] = np.nan
        return out

    monkeypatch.setattr(calibration, "episode_log_likelihood", broken_for_the_chosen)
    again, report = choose_lookahead(arrays, params)
    assert again != steps and str(steps) not in report["candidates"]


class SpreadFakeModels(FakeModels):
    """FakeModels whose Γ also says how sure it is of θ: ``spread[id(features)]`` (T,) is the θ
    variance its output implies, floored in as `ModelSet.measure_with` does."""

    observation = type("Obs", (), {"has_theta_spread": True, "backend": "fake"})()

    def __init__(self, R, Q):
        super().__init__(R, Q)
        self.spread: dict[int, np.ndarray] = {}

    def measure_with(self, features, glance=None, *, theta_floor):
        z, R = super().measure(features, glance)
        if theta_floor:
            R[:, 2, 2] = np.maximum(R[:, 2, 2], self.spread[id(features)])
        return z, R


def _theta_glitched(seed, informative):
    """Episodes with a tenth of their rows' θ measurements off by σ 1.5 rad; the spread says
    which rows where ``informative``, other rows (as many) where not."""
    syns, eps = _episodes(16, 200, seed, fraction=0.5, tau_s=2.0)
    models = SpreadFakeModels(syns[0].R[0], syns[0].Q[0])
    rng = np.random.default_rng(seed + 1)
    out = []
    for ep in eps:
        bad = rng.random(len(ep)) < 0.1
        features = ep.features.copy()
        features[bad, 2] += rng.normal(0.0, 1.5, bad.sum())
        flagged = bad if informative else rng.permutation(bad)
        models.spread[id(features)] = np.where(flagged, 1.5 ** 2, 0.0)
        out.append(dataclasses.replace(ep, features=features))
    return models, out


def test_theta_floor_is_kept_where_gammas_spread_tells_the_bad_rows_and_not_elsewhere():
    for informative in (True, False):
        models, eps = _theta_glitched(41, informative)
        # a diffuse first pose: the θ rows alone must tell the floor (a start prior pins θ)
        cal = fit_calibration(models, eps, cfg=dataclasses.replace(
            FAST, lookahead=False, residual_scale=False, start_prior=False))
        report = cal["validation"]["theta_floor"]
        assert cal["measurement"]["theta_floor"] is informative, report
        assert (report["gain_per_theta_step"] > 0.1) is informative, report
    off = fit_calibration(models, eps, cfg=dataclasses.replace(FAST, theta_floor=False))
    assert off["measurement"]["theta_floor"] is False and "theta_floor" not in off["validation"]
