"""Observation models: windows, known-answer recovery, determinism, save/load, shapes, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hapticpose.data import feature_set
from hapticpose.estimation.metrics import orientation_rmse_deg, position_rmse_mm
from hapticpose.estimation.observation import (
    BACKENDS,
    LocalGPObservationModel,
    MLPObservationModel,
    ModelFileError,
    load_observation,
)
from hapticpose.estimation.observation.gp import LocalGPConfig, local_gp_predict
from hapticpose.estimation.observation.nets import FitConfig
from hapticpose.estimation.observation.windows import ModelInputError, PoseCoder, make_windows
from tests.models.synth import synthetic_episodes

FAST = FitConfig(epochs=40, batch_size=64, lr=3e-3, patience=40)


@pytest.fixture(scope="module")
def episodes():
    return synthetic_episodes(n=40, rows=40, seed=1)


def _pooled(model, eps, glance=False):
    pred = np.concatenate([model.predict(ep.features, ep.pose[0] if glance else None)
                           for ep in eps])
    return pred, np.concatenate([ep.pose for ep in eps])


def _assert_learned(pred, truth):
    """Error well below the spread of the truth (what a model that learned nothing scores)."""
    mean = np.repeat(truth.mean(0, keepdims=True), len(truth), 0)
    mean[:, 2] = 0.0
    assert position_rmse_mm(pred, truth) < 0.2 * position_rmse_mm(mean, truth)
    assert orientation_rmse_deg(pred, truth) < 0.3 * orientation_rmse_deg(mean, truth)


def test_make_windows_is_causal_and_padded():
    f = np.arange(12, dtype=float).reshape(6, 2)
    w = make_windows(f, 3)
    assert w.shape == (6, 3, 2)
    np.testing.assert_array_equal(w[0], [[0, 1], [0, 1], [0, 1]])
    np.testing.assert_array_equal(w[1], [[0, 1], [0, 1], [2, 3]])
    np.testing.assert_array_equal(w[5], f[3:6])


def test_pose_coder_round_trip_across_pi():
    pose = np.array([[1.0, 2.0, np.pi - 0.01], [3.0, -4.0, -np.pi + 0.01], [0.0, 0.0, 0.3]])
    coder = PoseCoder.fit(pose)
    back = coder.decode(coder.encode(pose))
    np.testing.assert_allclose(back, pose, atol=1e-12)


@pytest.mark.parametrize("backend", ["mlp", "lstm"])
def test_neural_recovers_known_map(episodes, backend):
    fs = feature_set(7)
    model = BACKENDS[backend](fs, 5, fit=FAST)
    model.fit(episodes[:30], seed=0, validation=episodes[30:33])
    pred, truth = _pooled(model, episodes[33:])
    _assert_learned(pred, truth)


def test_gp_recovers_known_map(episodes):
    model = LocalGPObservationModel(feature_set(7), 5, LocalGPConfig(neighbours=50,
                                                                     hyper_rows=200))
    model.fit(episodes[:30], seed=0)
    pred, truth = _pooled(model, episodes[33:])
    _assert_learned(pred, truth)


def test_local_gp_matches_exact_gp_when_k_covers_all():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 2))
    y = np.sin(x[:, :1]) + 0.1 * rng.normal(size=(40, 1))
    q = rng.normal(size=(5, 2))
    mean, var = local_gp_predict(q, x, y, cKDTree(x), 1.3, 0.05, neighbours=40)
    k = lambda a, b: 1.3 * np.exp(-0.5 * ((a[:, None] - b[None]) ** 2).sum(-1))  # noqa: E731
    kinv = np.linalg.inv(k(x, x) + 0.05 * np.eye(40))
    np.testing.assert_allclose(mean, k(q, x) @ kinv @ y, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, 1.3 - np.einsum("ij,jk,ik->i", k(q, x), kinv, k(q, x)),
                               rtol=1e-6, atol=1e-10)


def test_same_seed_same_model(episodes):
    fs = feature_set(5)
    fit = FitConfig(epochs=3, batch_size=128, patience=3)
    a = MLPObservationModel(fs, 5, fit=fit).fit(episodes[:10], seed=3)
    b = MLPObservationModel(fs, 5, fit=fit).fit(episodes[:10], seed=3)
    c = MLPObservationModel(fs, 5, fit=fit).fit(episodes[:10], seed=4)
    ep = episodes[20]
    np.testing.assert_array_equal(a.predict(ep.features), b.predict(ep.features))
    assert not np.allclose(a.predict(ep.features), c.predict(ep.features))


@pytest.mark.parametrize("backend", ["mlp", "lstm", "gp"])
@pytest.mark.parametrize("number", [7, 9])
def test_save_load_identical_and_torch_agrees(tmp_path, episodes, backend, number):
    fs = feature_set(number)
    if backend == "gp":
        model = LocalGPObservationModel(fs, 5, LocalGPConfig(neighbours=20, hyper_rows=100))
    else:
        model = BACKENDS[backend](fs, 5, fit=FitConfig(epochs=2, batch_size=128))
    model.fit(episodes[:6], seed=0)
    model.save(tmp_path / "obs")
    loaded = load_observation(tmp_path / "obs")
    ep = episodes[20]
    g = ep.pose[0] if fs.glance else None
    np.testing.assert_array_equal(model.predict(ep.features, g), loaded.predict(ep.features, g))
    win = make_windows(ep.features, 5)
    gl = None if g is None else np.repeat(g[None], len(ep), 0)
    t = loaded.torch_predict(torch.as_tensor(win), None if gl is None else torch.as_tensor(gl))
    assert t.shape == (len(ep), 3)
    np.testing.assert_allclose(t.numpy(), loaded.predict_windows(win, gl), atol=1e-4)


def test_shape_and_glance_errors(episodes):
    model = MLPObservationModel(feature_set(9), 5, fit=FitConfig(epochs=1))
    model.fit(episodes[:4], seed=0)
    ep = episodes[5]
    with pytest.raises(ModelInputError, match="glance"):
        model.predict(ep.features)
    with pytest.raises(ModelInputError, match=r"\(N, 6\)"):
        model.predict(ep.features[:, :5], ep.pose[0])
    with pytest.raises(ModelInputError, match="windows"):
        model.predict_windows(np.zeros((3, 4, 6)), np.zeros((3, 3)))
    bad = ep.features.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ModelInputError, match="non-finite"):
        model.predict(bad, ep.pose[0])


def test_corrupted_component_is_a_clear_error(tmp_path, episodes):
    model = MLPObservationModel(feature_set(7), 5, fit=FitConfig(epochs=1)).fit(episodes[:4])
    d = tmp_path / "obs"
    model.save(d)
    blob = bytearray((d / "weights.safetensors").read_bytes())
    blob[-5] ^= 0xFF
    (d / "weights.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ModelFileError, match="corrupted"):
        load_observation(d)
    (d / "component.json").write_text("{not json")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_observation(d)
    model.save(d)
    manifest = json.loads((d / "component.json").read_text())
    manifest["feature_set"]["columns"] = [0, 1]
    (d / "component.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelFileError, match="feature set 7"):
        load_observation(d)
    with pytest.raises(ModelFileError, match="missing"):
        load_observation(tmp_path / "nothing")


@pytest.mark.parametrize("backend", ["mlp", "lstm"])
@pytest.mark.parametrize("number", [7, 9])
def test_ensemble_fast_paths_agree_with_member_mean(episodes, backend, number):
    """Batches ≤ FUSED_MAX_BATCH use the block-diagonal fused ensemble: the members' mean of
    the trained module; the bf16 batched path gives them to bf16 rounding, in chunks."""
    from hapticpose.estimation.inference import run_batched, to_inference
    from hapticpose.estimation.observation.neural import encode_glance

    fs = feature_set(number)
    model = BACKENDS[backend](fs, 5, fit=FitConfig(epochs=2, batch_size=128), members=3)
    model.fit(episodes[:6], seed=0)
    net = model.net
    fast = to_inference(net)
    ep = episodes[21]
    win = torch.as_tensor(make_windows(ep.features, 5)[:8], dtype=torch.float32)
    extra = None
    if fs.glance:
        extra = torch.as_tensor(encode_glance(np.repeat(ep.pose[:1], 8, 0)), dtype=torch.float32)
    with torch.no_grad():
        fused = fast(win, extra)
        mean = net.mean(win, extra)
    assert fast.fused_head is not fast.member_head[0]
    np.testing.assert_allclose(fused.numpy(), mean.numpy(), rtol=1e-5, atol=1e-5)
    # the big-batch path (member loop) agrees with the fused rows
    big = fast(torch.cat([win] * 4), None if extra is None else torch.cat([extra] * 4))
    np.testing.assert_allclose(big[:8].numpy(), fused.numpy(), rtol=1e-5, atol=1e-5)
    windows = make_windows(ep.features, 5)
    ex = encode_glance(np.repeat(ep.pose[:1], len(windows), 0)) if fs.glance else None
    ref = run_batched(net, windows, ex)
    b16 = run_batched(net, windows, ex, chunk=64, precision="bfloat16")
    err, scale = np.abs(b16 - ref), np.abs(ref).max()
    assert b16.shape == ref.shape and 0 < err.max() < 0.05 * scale
    assert np.sqrt((err ** 2).mean()) < 0.01 * scale
    with pytest.raises(ValueError, match="precision"):
        run_batched(net, windows, ex, precision="float16")


def test_gp_glance_is_offset_not_kernel_input(episodes):
    """Sets 8/9: the local GP predicts the pose relative to the glance from the features only."""
    fs = feature_set(9)
    model = LocalGPObservationModel(fs, 5, LocalGPConfig(neighbours=20, hyper_rows=100))
    model.fit(episodes[:6], seed=0)
    assert model._train_x.shape[1] == len(fs.columns)
    ep = episodes[20]
    shifted = ep.pose[0] + np.array([5.0, -3.0, 0.0])
    np.testing.assert_allclose(model.predict(ep.features, shifted)[:, :2],
                               model.predict(ep.features, ep.pose[0])[:, :2] + [5.0, -3.0])



@pytest.mark.parametrize("backend", ["mlp", "lstm"])
def test_member_spread_is_the_members_position_spread(episodes, backend):
    """`member_position_spread` is σ_x + σ_y of the trained module's members' decoded poses;
    a one-member Γ says it has no members to disagree."""
    fs = feature_set(7)
    model = BACKENDS[backend](fs, 5, fit=FitConfig(epochs=2, batch_size=128), members=3)
    model.fit(episodes[:6], seed=0)
    ep = episodes[21]
    windows = make_windows(ep.features, 5)
    start = np.repeat(ep.features[:1], len(windows), axis=0)
    spread = model.member_position_spread(windows, None, start)
    ens = model._ensemble()
    with torch.no_grad():
        out = ens(torch.as_tensor(model._shifted_checked(windows, start),
                                  dtype=torch.float32)).numpy().astype(np.float64)
    poses = np.stack([model.coder.decode(o) for o in out])
    expected = poses[:, :, :2].std(axis=0).sum(axis=1)
    assert model.has_member_spread and spread.shape == (len(windows),)
    np.testing.assert_allclose(spread, expected, rtol=1e-4, atol=1e-4)
    assert (spread > 0).all()
    single = BACKENDS[backend](fs, 5, fit=FitConfig(epochs=1, batch_size=128), members=1)
    single.fit(episodes[:3], seed=0)
    assert not single.has_member_spread
    with pytest.raises(NotImplementedError, match="members"):
        single.member_position_spread(windows, None, start)
