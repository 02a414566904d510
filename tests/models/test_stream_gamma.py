"""The stream Γ: it learns, it reads an episode the same in one call or row by row, its rollout
is its own step-by-step use, and it lives in the model set (saved, hashed, loaded)."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from hapticpose.data.features import feature_set
from hapticpose.estimation.learned.components import ModelFileError
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.observation.stream import StreamObservationModel
from hapticpose.estimation.observation.windows import ModelInputError
from hapticpose.estimation.training import TrainConfig, train
from tests.models.sealing import reseal
from tests.models.synth import synthetic_episodes

FAST = dataclasses.replace(StreamObservationModel.default_fit, epochs=40, patience=40)


@pytest.fixture(scope="module")
def fitted():
    eps = synthetic_episodes(n=24, rows=60, seed=5)
    # the synthetic pose is a function of the absolute angles: no start-relative inputs
    model = StreamObservationModel(feature_set(7), hidden=32, head=64, fit=FAST,
                                   start_relative=())
    model.fit(eps[:18], seed=0, validation=eps[18:])
    return model, eps


def _rmse_mm(pred: np.ndarray, pose: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((pred[:, :2] - pose[:, :2]) ** 2, axis=1))))


def test_learns_the_known_map_on_held_out_episodes(fitted):
    model, eps = fitted
    held = eps[18:]
    pose = np.concatenate([ep.pose for ep in held])
    pred = np.concatenate([model.predict(ep.features) for ep in held])
    spread = _rmse_mm(np.repeat(pose.mean(0, keepdims=True), len(pose), 0), pose)
    assert _rmse_mm(pred, pose) < 0.5 * spread, (_rmse_mm(pred, pose), spread)
    assert model.info["epochs"] >= 1 and model.info["best_val_loss"] is not None


def test_row_by_row_equals_one_pass_and_is_causal(fitted):
    model, eps = fitted
    f = eps[19].features
    whole = model.predict(f)
    state = model.begin(f[0])
    pieces = np.concatenate([model.advance(state, f[i:i + 7]) for i in range(0, len(f), 7)])
    np.testing.assert_allclose(pieces, whole, atol=1e-4)
    assert state.rows == len(f)
    changed = f.copy()
    changed[40:] += 0.05
    np.testing.assert_allclose(model.predict(changed)[:40], whole[:40], atol=1e-6)


def test_rollout_equals_its_step_by_step_use(fitted):
    model, eps = fitted
    f = eps[20].features
    state = model.begin(f[0])
    model.advance(state, f[:25])
    rng = np.random.default_rng(1)
    predicted = f[24] + np.cumsum(rng.normal(0, [0.003, 0.003, 2, 2, 2, 2], (6, 8, 6)), axis=1)
    before = copy.deepcopy(state)
    out = model.rollout(state, torch.as_tensor(predicted, dtype=torch.float32))
    assert out.shape == (6, 8, 3)
    for k in range(6):
        s = copy.deepcopy(before)
        steps = np.stack([model.advance(s, predicted[k, j:j + 1])[0] for j in range(8)])
        np.testing.assert_allclose(out[k].numpy(), steps, atol=1e-4)
    # the reach's state is not moved by a rollout
    np.testing.assert_array_equal(state.hc[0].numpy(), before.hc[0].numpy())
    assert state.rows == before.rows


def test_glance_set_needs_and_uses_the_glance():
    eps = synthetic_episodes(n=10, rows=40, seed=6)
    model = StreamObservationModel(feature_set(9), hidden=16, head=16,
                                   fit=dataclasses.replace(FAST, epochs=3))
    model.fit(eps[:8], seed=0, validation=eps[8:])
    f = eps[9].features
    with pytest.raises(ModelInputError, match="glance"):
        model.predict(f)
    a = model.predict(f, np.array([0.0, 120.0, 0.0]))
    b = model.predict(f, np.array([5.0, 120.0, 0.0]))
    assert not np.allclose(a, b)


def test_bad_inputs_are_one_line_errors(fitted):
    model, eps = fitted
    with pytest.raises(ModelInputError, match="shape"):
        model.predict(eps[0].features[:, :5])
    state = model.begin(eps[0].features[0])
    with pytest.raises(ModelInputError, match="no row"):
        model.rollout(state, torch.zeros((2, 3, 6)))
    no_pose = dataclasses.replace(eps[0], pose=None)
    with pytest.raises(ModelInputError, match="no true pose"):
        StreamObservationModel(feature_set(7)).fit([no_pose])


def test_train_stores_it_in_the_set_and_load_checks_it(tmp_path):
    eps = synthetic_episodes(n=30, rows=50, seed=2)
    out = tmp_path / "set"
    models, report = train(TrainConfig(out=str(out), features=7, observation="mlp", seed=0,
                                       epochs=4, stream_gamma=True, calibrate=False,
                                       progress=False), episodes=eps)
    assert report["validation_stream_observation"]["position_rmse_mm"] > 0
    loaded = ModelSet.load(out)
    assert loaded.manifest["components"]["stream_observation"]["backend"] == "stream-lstm"
    f = eps[-1].features
    np.testing.assert_array_equal(loaded.stream_observation.predict(f),
                                  models.stream_observation.predict(f))
    # a set without it loads without it, and says so in its manifest
    plain = tmp_path / "plain"
    loaded.stream_observation = None
    loaded.save(plain)
    assert ModelSet.load(plain).stream_observation is None
    # its weights are covered by the set's hashes, and bad weights are refused in one line
    weights = out / "stream_observation" / "weights.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[-1] ^= 0xFF
    weights.write_bytes(bytes(blob))
    with pytest.raises(ModelFileError, match="stream_observation"):
        ModelSet.load(out)
    reseal(out)
    with pytest.raises(ModelFileError):
        ModelSet.load(out)


def test_models_upgrade_fits_a_stream_gamma_for_a_set_without_one(tmp_path, capsys):
    from hapticpose.cli import main
    from hapticpose.data import EpisodeStore

    eps = synthetic_episodes(n=30, rows=40, seed=4)
    EpisodeStore(tmp_path / "data").write(eps)
    src, dst = tmp_path / "old", tmp_path / "new"
    train(TrainConfig(out=str(src), features=7, observation="mlp", seed=0, epochs=3,
                      stream_gamma=False, calibrate=False, progress=False), episodes=eps)
    assert ModelSet.load(src).stream_observation is None
    before = sorted((p.name, p.stat().st_mtime_ns) for p in src.rglob("*"))
    assert main(["models", "upgrade", str(src), "--out", str(dst), "--stream-data",
                 str(tmp_path / "data")]) == 0
    assert sorted((p.name, p.stat().st_mtime_ns) for p in src.rglob("*")) == before
    new = ModelSet.load(dst)
    assert new.stream_observation is not None
    f = eps[0].features
    np.testing.assert_array_equal(new.measure(f)[0], ModelSet.load(src).measure(f)[0])
    # the set's own episodes must be there: anything else is a one-line error
    EpisodeStore(tmp_path / "other").write(synthetic_episodes(n=3, rows=40, seed=99))
    capsys.readouterr()
    assert main(["models", "upgrade", str(src), "--out", str(tmp_path / "x"), "--stream-data",
                 str(tmp_path / "other")]) == 1
    err = capsys.readouterr().err.strip()
    assert "none of the set's" in err and "train episodes" in err and "\n" not in err
    assert not (tmp_path / "x").exists()
