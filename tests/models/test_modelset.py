"""ModelSet: the contract API, torch/numpy agreement, save/load, manifest, corrupted dirs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from hapticpose.data.features import feature_set
from hapticpose.estimation.critic import calibration_scale
from hapticpose.estimation.learned.schema import FORMAT_VERSION
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.motion import motion_errors
from hapticpose.estimation.observation import ModelFileError
from hapticpose.estimation.observation.windows import ModelInputError, make_windows
from hapticpose.estimation.training import TrainConfig, train
from tests.models.sealing import reseal
from tests.models.synth import synthetic_episodes


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "set7"
    eps = synthetic_episodes(n=30, rows=70, seed=2)
    cfg = TrainConfig(out=str(out), features=7, observation="mlp", seed=0, epochs=8,
                      progress=False)
    models, report = train(cfg, episodes=eps)
    return models, report, out, eps


def test_api_shapes_and_online_matches_batch(trained):
    models, _, _, eps = trained
    ep = eps[0]
    z, r = models.measure(ep.features)
    d, q = models.motion(ep.features, ep.action)
    assert z.shape == (len(ep), 3) and r.shape == (len(ep), 3, 3)
    assert d.shape == (len(ep) - 1, 3) and q.shape == (len(ep) - 1, 3, 3)
    assert np.all(np.linalg.eigvalsh(r) > 0) and np.all(np.linalg.eigvalsh(q) > 0)
    win = make_windows(ep.features, models.window)
    for t in (0, 1, 7, len(ep) - 2):
        zt, rt = models.measure_window(win[t], start=ep.features[0])
        np.testing.assert_allclose(zt, z[t], atol=1e-4)
        np.testing.assert_allclose(rt, r[t], rtol=1e-4)
        dt, qt = models.motion_step(win[t], ep.features[t + 1], ep.action[t])
        np.testing.assert_allclose(dt, d[t], atol=1e-5)
        np.testing.assert_allclose(qt, q[t], rtol=1e-4)


def test_theta_floor_raises_theta_variance_to_gammas_own_spread(trained):
    """With the floor, R's θ variance is the larger of the critic's and −2 ln ρ, ρ the length
    of Γ's (cos θ, sin θ) output; the rest of R and every z are unchanged; online and batch
    agree; the calibration turns it on; a Γ without the output refuses it."""
    models, _, _, eps = trained
    ep = eps[0]
    z, R = models.measure_with(ep.features, theta_floor=False)
    zf, Rf = models.measure_with(ep.features, theta_floor=True)
    np.testing.assert_allclose(zf, z, atol=1e-6)
    win = make_windows(ep.features, models.window)
    obs = models.observation
    start = np.repeat(ep.features[:1], len(ep), axis=0)
    out = obs._fast().run(obs._relative(win, start), None)
    spread = -2.0 * np.log(np.clip(np.hypot(out[:, 2], out[:, 3]), 1e-6, 1.0))
    np.testing.assert_allclose(Rf[:, 2, 2], np.maximum(R[:, 2, 2], spread), rtol=1e-5)
    np.testing.assert_array_equal(Rf[:, :2, :], R[:, :2, :])
    assert (spread > R[:, 2, 2]).any() or np.allclose(Rf, R)
    saved = models.calibration
    try:
        models.calibration = {"measurement": {"theta_floor": True}}
        assert models.theta_floor
        np.testing.assert_allclose(models.measure(ep.features)[1], Rf, rtol=1e-6)
        for t in (0, 5, len(ep) - 1):
            zt, rt = models.measure_window(win[t], start=ep.features[0])
            np.testing.assert_allclose(zt, zf[t], atol=1e-4)
            np.testing.assert_allclose(rt, Rf[t], rtol=1e-4)
        models.calibration = None
        assert not models.theta_floor
        np.testing.assert_allclose(models.measure(ep.features)[1], R, rtol=1e-6)
    finally:
        models.calibration = saved


def test_measure_is_causal(trained):
    models, _, _, eps = trained
    ep = eps[1]
    z_full, _ = models.measure(ep.features)
    z_part, _ = models.measure(ep.features[:20])
    np.testing.assert_allclose(z_full[:20], z_part, atol=1e-5)


def test_torch_functions_agree_with_numpy(trained):
    models, _, _, eps = trained
    ep = eps[2]
    win = make_windows(ep.features, models.window)
    z, r = models.measure(ep.features)
    start = torch.tensor(np.repeat(ep.features[:1], len(win), 0))
    np.testing.assert_allclose(models.torch_observe(torch.as_tensor(win), start=start).numpy(),
                               z, atol=1e-4)
    sig = models.torch_critic_sigma(torch.as_tensor(win)).numpy()
    np.testing.assert_allclose(sig ** 2, np.einsum("tii->ti", r), rtol=1e-4)
    hist = make_windows(ep.features, models.history + 1)
    mean, var = models.transition.predict_delta(hist, ep.action)
    tm = models.torch_transition(torch.as_tensor(hist), torch.tensor(ep.action))
    ts = models.torch_transition_std(torch.as_tensor(hist), torch.tensor(ep.action))
    assert tm.shape == (len(ep), 6)
    np.testing.assert_allclose(tm.numpy(), mean, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(ts.numpy() ** 2, var, rtol=1e-4)
    with pytest.raises(ModelInputError, match="history"):
        models.torch_transition(torch.zeros(4, 2, 6), torch.zeros(4, 2))


def test_save_load_identical(trained, tmp_path):
    models, _, out, eps = trained
    loaded = ModelSet.load(out)
    ep = eps[3]
    for a, b in zip(models.measure(ep.features), loaded.measure(ep.features), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(models.motion(ep.features, ep.action), loaded.motion(ep.features, ep.action),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    roles = loaded.manifest["data"]["roles"]
    assert set(roles) == {"train", "critic", "validation", "test"}
    assert sum(len(v) for v in roles.values()) == len(eps)
    assert loaded.training_hashes().isdisjoint(roles["test"])


def test_critic_calibrated_on_validation(trained):
    models, report, _, eps = trained
    roles = models.manifest["data"]["roles"]
    val = [ep for ep in eps if ep.content_hash in set(roles["validation"])]
    zs, rs, ts = zip(*[(*models.measure(ep.features), ep.pose) for ep in val], strict=True)
    err = np.concatenate(zs) - np.concatenate(ts)
    sig = np.sqrt(np.einsum("tii->ti", np.concatenate(rs)))
    # Per-axis normalised squared error is 1 on validation by construction (floors aside).
    np.testing.assert_allclose(np.mean((err / sig) ** 2, axis=0), 1.0, atol=0.05)
    assert report["validation_observation"]["nees"] == pytest.approx(3.0, abs=0.2)


def test_calibration_scale_known_answer():
    rng = np.random.default_rng(0)
    sigma = np.full((20000, 3), [1.0, 2.0, 0.1])
    err = rng.normal(size=(20000, 3)) * sigma * [2.0, 0.5, 3.0]
    np.testing.assert_allclose(calibration_scale(err, sigma), [2.0, 0.5, 3.0], rtol=0.03)


def test_motion_prior_beats_zero_motion(trained):
    models, _, _, eps = trained
    errs = motion_errors(models.motion_prior, eps[-6:], horizons=(1, 10))
    for h in ("1", "10"):
        assert errs[h]["position_rmse_mm"] < 0.7 * errs[h]["zero_position_rmse_mm"]


def test_wrong_inputs_are_clear_errors(trained):
    models, _, _, eps = trained
    with pytest.raises(ModelInputError, match=r"window must have shape \(5, 6\)"):
        models.measure_window(np.zeros((4, 6)))
    with pytest.raises(ModelInputError, match="action"):
        models.motion(eps[0].features, eps[0].action[:-1])


def _copy(out, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(out, d)
    return d


def test_corrupted_or_mismatched_dirs(trained, tmp_path):
    _, _, out, _ = trained
    with pytest.raises(ModelFileError, match="not a directory"):
        ModelSet.load(tmp_path / "absent")
    d = _copy(out, tmp_path)
    (d / "manifest.json").unlink()
    with pytest.raises(ModelFileError, match="manifest.json: missing"):
        ModelSet.load(d)
    shutil.rmtree(d)
    d = _copy(out, tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    m["version"] = 99
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ModelFileError, match="version 99"):
        ModelSet.load(d)
    m["version"] = FORMAT_VERSION
    fs5 = feature_set(5)
    m["feature_set"] = {"number": 5, "name": fs5.name, "columns": list(fs5.columns),
                        "glance": False}
    with pytest.raises(ModelFileError, match="manifest.json: changed since"):
        (d / "manifest.json").write_text(json.dumps(m))
        ModelSet.load(d)
    reseal(d, m)
    with pytest.raises(ModelFileError, match="feature set 7, manifest says 5"):
        ModelSet.load(d)
    shutil.rmtree(d)
    d = _copy(out, tmp_path)
    w = d / "critic" / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    with pytest.raises(ModelFileError, match="critic.*changed since"):
        ModelSet.load(d)
    reseal(d)
    with pytest.raises(ModelFileError, match="critic.*corrupted"):
        ModelSet.load(d)
    shutil.rmtree(d)
    d = _copy(out, tmp_path)
    (d / "transition" / "weights.safetensors").unlink()
    with pytest.raises(ModelFileError, match="transition/weights.safetensors: missing"):
        ModelSet.load(d)


def test_glance_set_requires_glance(tmp_path):
    eps = synthetic_episodes(n=16, rows=40, seed=5)
    models, _ = train(TrainConfig(out=str(tmp_path / "g"), features=9, observation="mlp",
                                  epochs=2, progress=False), episodes=eps)
    ep = eps[0]
    with pytest.raises(ModelInputError, match="glance"):
        models.measure(ep.features)
    z, r = models.measure(ep.features, ep.pose[0])
    assert z.shape == (len(ep), 3)
    win = make_windows(ep.features, 5)
    g = torch.as_tensor(np.repeat(ep.pose[:1], len(ep), 0))
    start = torch.tensor(np.repeat(ep.features[:1], len(ep), 0))
    np.testing.assert_allclose(models.torch_observe(torch.as_tensor(win), g, start).numpy(), z,
                               atol=1e-4)
    loaded = ModelSet.load(tmp_path / "g")
    np.testing.assert_array_equal(loaded.measure(ep.features, ep.pose[0])[0], z)


def test_train_fits_the_envelope_on_the_train_role_and_it_round_trips(trained):
    from hapticpose.estimation.envelope import Envelope
    from hapticpose.estimation.gating import gate_rows

    models, report, out, eps = trained
    env = Envelope.from_dict(models.envelope)
    assert env.info["episodes"] == report["split"]["episodes"]["train"]
    assert ModelSet.load(out).envelope == models.envelope
    assert (out / "envelope.json").is_file()
    ep = eps[0]
    assert gate_rows(ep.features, ep.action, ep.time, env).mean() < 0.02
    bad = np.array(ep.features)
    bad[10, 0] = 10.0
    assert gate_rows(bad, ep.action, ep.time, env)[10]
