"""DESIGN.md §8 contracts of ``estimate`` / ``evaluate`` with a real (tiny) trained model set.

Causal estimators use no row after t; ``--glance`` uses the true pose of row 0 and nothing
else; the npz has the documented keys, shapes and dtypes; ``--plots`` writes one figure per
episode; the online ``step`` takes a ``HapticSample`` as ``Hand.read()`` returns it.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.drivers.base import HapticSample
from hapticpose.estimation.episode_runs import run_estimator
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.registry import make_estimator
from tests.models.synth import synthetic_episodes, train_synthetic_set

CAUSAL = ["observation", "pf", "fixed-lag", "ukf"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(store dir, models dir, episodes) of a 16-episode synthetic store and an MLP model set."""
    eps = synthetic_episodes(n=16, rows=40, seed=11)
    store, models = train_synthetic_set(tmp_path_factory.mktemp("contracts"), eps, seed=2)
    return store, models, eps


@pytest.fixture(scope="module")
def model_set(trained):
    return ModelSet.load(trained[1])


@pytest.mark.parametrize("name", ["pf", "fixed-lag", "smoother"])
def test_estimate_npz_contract(trained, tmp_path, name):
    store, models, eps = trained
    out = tmp_path / f"{name}.npz"
    assert main(["estimate", "--models", str(models), "--data", str(store), "--estimator", name,
                 "--seed", "1", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert set(z.files) == {"source", "offsets", "time", "mean", "cov", "gated", "truth"}
        assert z["time"].dtype == np.float64 and z["time"].shape == (40 * len(eps),)
        assert z["gated"].dtype == bool and z["gated"].shape == (40 * len(eps),)
        for e, ep in enumerate(eps):
            rows = slice(z["offsets"][e], z["offsets"][e + 1])
            np.testing.assert_array_equal(z["time"][rows], ep.time)
            np.testing.assert_array_equal(z["truth"][rows], ep.pose)
        assert z["source"].shape == (len(eps),) and z["source"].dtype.kind == "U"
        assert all(s.startswith("/") for s in z["source"])
        assert z["offsets"].dtype == np.int64 and z["offsets"].shape == (len(eps) + 1,)
        assert z["offsets"][0] == 0 and z["offsets"][-1] == 40 * len(eps)
        assert z["mean"].dtype == np.float64 and z["mean"].shape == (40 * len(eps), 3)
        assert z["cov"].dtype == np.float64 and z["cov"].shape == (40 * len(eps), 3, 3)
        assert np.isfinite(z["mean"]).all() and np.isfinite(z["cov"]).all()
        assert (np.abs(z["mean"][:, 2]) <= np.pi + 1e-9).all()
        eig = np.linalg.eigvalsh(z["cov"])
        assert (eig > 0).all()


@pytest.mark.parametrize("name", CAUSAL)
def test_causal_estimators_use_no_later_row(model_set, trained, name):
    """Estimates of a prefix equal the full run's first rows (to the float32 networks' last
    bits, which depend on the batch size)."""
    ep = trained[2][3]
    full = make_estimator(name, model_set, seed=4).estimate(ep)
    for k in (1, 7, 23):
        part = make_estimator(name, model_set, seed=4).estimate(ep.slice(0, k))
        np.testing.assert_allclose(part.mean, full.mean[:k], rtol=0, atol=1e-5)
        np.testing.assert_allclose(part.cov, full.cov[:k], rtol=1e-5, atol=1e-9)


def test_the_smoother_is_not_causal(synthetic, fake_models):
    """The prefix check can fail: the smoother's row 6 moves when later rows are added.

    (Fake models with an independent odometry: the tiny trained set keeps the Γ-difference
    motion prior, which agrees exactly with its measurements, so nothing would move there.)
    """
    from conftest import episode_from_synthetic

    ep = episode_from_synthetic(synthetic)
    full = make_estimator("smoother", fake_models).estimate(ep)
    part = make_estimator("smoother", fake_models).estimate(ep.slice(0, 7))
    assert np.abs(part.mean[6, :2] - full.mean[6, :2]).max() > 1e-3
    for name in ("pf", "fixed-lag"):
        full = make_estimator(name, fake_models, seed=1).estimate(ep)
        part = make_estimator(name, fake_models, seed=1).estimate(ep.slice(0, 7))
        np.testing.assert_allclose(part.mean, full.mean[:7], rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", CAUSAL + ["smoother"])
def test_glance_uses_only_the_true_pose_of_row_zero(model_set, trained, name):
    ep = trained[2][5]
    rng = np.random.default_rng(0)
    scrambled = replace(ep, pose=np.vstack([ep.pose[:1],
                                            rng.normal(0.0, 50.0, (len(ep) - 1, 3))]))
    a = run_estimator(make_estimator(name, model_set, seed=2), [ep], glance=True)[0]
    b = run_estimator(make_estimator(name, model_set, seed=2), [scrambled], glance=True)[0]
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)
    c = run_estimator(make_estimator(name, model_set, seed=2), [ep], glance=False)[0]
    if name != "observation":  # and the glance does change the estimate
        assert np.abs(a.mean[0] - c.mean[0]).max() > 1e-6


@pytest.mark.parametrize("name", ["pf", "fixed-lag"])
def test_online_step_takes_a_haptic_sample(model_set, trained, name):
    ep = trained[2][2]
    a = make_estimator(name, model_set, seed=3)
    b = make_estimator(name, model_set, seed=3)
    a.reset(None)
    b.reset(None)
    for t in range(12):
        f = ep.features[t]
        sample = HapticSample(time=float(ep.time[t]), q=f[:2], load=f[2:4], force=f[4:])
        act = None if t == 0 else ep.action[t - 1]
        ma, ca = a.step(sample, act)
        mb, cb = b.step(f, act, float(ep.time[t]))
        np.testing.assert_array_equal(ma, mb)
        np.testing.assert_array_equal(ca, cb)
    with pytest.raises(ValueError, match="shape"):
        a.step(np.zeros(5), None)


def test_evaluate_json_and_plots(trained, tmp_path, capsys):
    store, models, _ = trained
    js = tmp_path / "ev.json"
    plots = tmp_path / "plots"
    assert main(["evaluate", "--models", str(models), "--data", str(store), "--estimators",
                 "observation,pf,fixed-lag,smoother", "--glance", "--json", str(js),
                 "--plots", str(plots), "--plot-every", "10", "--plot-episodes", "0"]) == 0
    res = json.loads(js.read_text())
    # per episode: every estimator, every scored episode, shares that sum to 1; the command
    # names the episode with the largest share of each estimator's NEES
    out = capsys.readouterr().out
    assert list(res["per_episode"]) == list(res["results"])
    for name, episodes in res["per_episode"].items():
        assert len(episodes) == res["episodes"]
        assert sum(e["rows"] for e in episodes) == res["rows"]
        for key in ("nees_share", "position_share", "rows_share"):
            assert np.isclose(sum(e[key] for e in episodes), 1.0)
        pooled = sum(e["nees"] * e["rows"] for e in episodes) / res["rows"]
        assert np.isclose(pooled, res["results"][name]["nees"])
        top = max(episodes, key=lambda e: e["nees_share"])
        assert any(line.split()[:1] == [name] and top["episode"] in line
                   for line in out.splitlines()), (name, out)
    # paired over the episodes: every estimator but the most accurate, and a printed line each
    paired = res["paired"]
    best = min(res["results"], key=lambda k: res["results"][k]["position_rmse_mm"])
    assert paired["reference"] == best and paired["episodes"] == res["episodes"]
    assert set(paired["estimators"]) == set(res["results"]) - {best}
    for name, d in paired["estimators"].items():
        assert np.isclose(d["position_rmse_difference_mm"],
                          res["results"][name]["position_rmse_mm"]
                          - res["results"][best]["position_rmse_mm"])
        assert d["bootstrap_sd_mm"] >= 0.0 and d["interval90_mm"][0] <= d["interval90_mm"][1]
        assert any(line.split()[:1] == [name] and "better on" in line
                   for line in out.splitlines()), (name, out)
    assert set(res) >= {"features", "episodes", "rows", "results"}
    assert list(res["results"]) == ["observation", "pf", "fixed-lag", "smoother"]
    for m in res["results"].values():
        assert set(m) == {"position_rmse_mm", "position_rmse_per_axis_mm",
                          "orientation_rmse_deg", "nees", "coverage95", "coverage95_position",
                          "coverage95_orientation", "loglik", "sigma_spearman",
                          "sigma_ratio_top_bottom_fifth", "ms_per_step", "gated_rows",
                          "within_episode_rmse_mm"}
        assert 0.0 <= m["within_episode_rmse_mm"] <= m["position_rmse_mm"] + 1e-9
        assert isinstance(m["gated_rows"], int) and 0 <= m["gated_rows"] <= 0.01 * res["rows"]
        assert np.isclose(m["position_rmse_per_axis_mm"], m["position_rmse_mm"] / np.sqrt(2))
        assert 0.0 <= m["coverage95"] <= 1.0
    for name in ("pf", "smoother"):
        assert len(list((plots / name).glob("*.png"))) == res["episodes"]


def test_bad_plot_options_are_one_line_errors(trained, tmp_path, capsys):
    store, models, _ = trained
    # an out-of-range number is a wrong command line: exit 2, before anything is loaded
    assert main(["evaluate", "--models", str(models), "--data", str(store), "--plots",
                 str(tmp_path / "p"), "--plot-every", "0"]) == 2
    err = capsys.readouterr().err
    assert "--plot-every" in err and len(err.strip().splitlines()) == 1


SPREAD_LAW = {"tau_s": [2.0, 4.0, 1.0], "intercept": [0.2, 0.1, 0.3], "slope": [0.5, 0.4, 0.8],
              "spread_slope": [1.2, 0.8, 0.5], "spread_tau_s": [4.0, 2.0, 8.0],
              "spread_ref_mm": 1.5}


@pytest.mark.parametrize("name", ["pf", "fixed-lag", "ukf"])
def test_a_law_with_the_members_spread_is_the_same_online_and_in_batch(model_set, trained,
                                                                         name):
    """A residual scale that reads Γ's members' spread: the batch path (one model call per
    episode) and the control loop's steps (one per sample) give the same covariances, and the
    spread changes them."""
    ep = trained[2][3]
    assert model_set.has_member_spread
    spread = model_set.member_spread(ep.features)
    start = ep.features[0]
    w = model_set.window
    z_batch, R_batch = model_set.measure(ep.features)
    for t in (0, 3, 20):
        rows = ep.features[max(t - w + 1, 0):t + 1]
        window = np.concatenate([np.repeat(rows[:1], w - len(rows), axis=0), rows])
        z, R, s = model_set.measure_window_with_spread(window, None, start)
        assert s == pytest.approx(spread[t], rel=1e-5)
        np.testing.assert_allclose(z, z_batch[t], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(R, R_batch[t], rtol=1e-5)
    a = make_estimator(name, model_set, seed=3, residual_scale=SPREAD_LAW)
    b = make_estimator(name, model_set, seed=3, residual_scale=SPREAD_LAW)
    batch, online = a.estimate(ep), b.estimate_online(ep)
    # Γ's float32 members at batch 1 and over the episode differ in their last digits
    np.testing.assert_allclose(batch.mean, online.mean, atol=1e-6)
    np.testing.assert_allclose(batch.cov, online.cov, rtol=1e-5, atol=1e-6)
    plain = {k: v for k, v in SPREAD_LAW.items() if not k.startswith("spread")}
    other = make_estimator(name, model_set, seed=3, residual_scale=plain).estimate(ep)
    assert not np.allclose(other.cov, batch.cov)
    np.testing.assert_allclose(other.mean, batch.mean, atol=1e-9)
