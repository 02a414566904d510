"""Γ with actuator angles relative to the episode's first row (``--relative-angles``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hapticpose.data import feature_set
from hapticpose.data.episode import Episode
from hapticpose.estimation.metrics import position_rmse_mm
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.observation import BACKENDS, load_observation
from hapticpose.estimation.observation.nets import FitConfig
from hapticpose.estimation.observation.neural import ANGLE_COLUMNS
from hapticpose.estimation.observation.windows import (
    ModelInputError,
    episode_starts,
    make_windows,
    relative_to_start,
)
from hapticpose.estimation.training import TrainConfig, TrainingError, train
from tests.models.synth import synthetic_episodes

FAST = FitConfig(epochs=25, batch_size=128, lr=6e-3, patience=25)


def drifting_episodes(n: int, rows: int = 40, seed: int = 0) -> list[Episode]:
    """Episodes whose read angles carry a per-episode baseline d (common to both fingers).

    The pose follows the true angles q; every episode starts from nearly the same grasp
    (q_0 ≈ 0.25 ± 0.002), but the angles are read as q + d with d ~ N(0, 0.04) — a raw-input Γ
    cannot separate d from motion, one relative to the first row can.
    """
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        q = 0.25 + rng.normal(0, 0.002, 2) + np.cumsum(rng.normal(0, 0.004, (rows, 2)), 0)
        other = np.array([-60.0, 60.0, 0.0, 40.0]) + np.cumsum(rng.normal(0, 2.0, (rows, 4)), 0)
        pose = np.column_stack([200.0 * (q[:, 0] - 0.25), 130.0 + 100.0 * (q[:, 1] - 0.25),
                                np.zeros(rows)])
        feats = np.column_stack([q + rng.normal(0, 0.04), other])
        eps.append(Episode(name=f"drift/ep{i}", object="drift", time=np.arange(rows) * 0.1,
                           features=feats, action=np.zeros((rows, 2)), pose=pose,
                           end_reason="load", plan=f"plan{i % 4}"))
    return eps


def test_relative_to_start_numpy_and_torch_agree():
    rng = np.random.default_rng(0)
    win = rng.normal(size=(4, 3, 6))
    start = rng.normal(size=(4, 6))
    base = np.array([0.2, 0.3])
    out = relative_to_start(win, start, (0, 1), base)
    np.testing.assert_allclose(out[:, :, :2], win[:, :, :2] - start[:, None, :2] + base)
    np.testing.assert_array_equal(out[:, :, 2:], win[:, :, 2:])
    t = relative_to_start(torch.as_tensor(win), torch.as_tensor(start), (0, 1), base)
    np.testing.assert_allclose(t.numpy(), out, atol=1e-12)


@pytest.mark.parametrize("backend", ["mlp", "lstm"])
def test_relative_angles_remove_a_per_episode_baseline(backend):
    eps = drifting_episodes(48, seed=2)
    fs = feature_set(4)
    errs = {}
    for rel in ((), ANGLE_COLUMNS):
        model = BACKENDS[backend](fs, 5, fit=FAST, start_relative=rel).fit(
            eps[:36], seed=0, validation=eps[36:40])
        pred = np.concatenate([model.predict(ep.features) for ep in eps[40:]])
        errs[rel] = position_rmse_mm(pred, np.concatenate([ep.pose for ep in eps[40:]]))
    # the baseline is worth ~ 200 · 0.04 = 8 mm in x: the raw model cannot remove it
    assert errs[ANGLE_COLUMNS] < 0.5 * errs[()], errs


def test_save_load_identical_torch_agrees_and_needs_start(tmp_path):
    eps = synthetic_episodes(n=8, rows=30, seed=3)
    model = BACKENDS["lstm"](feature_set(9), 5, fit=FitConfig(epochs=2, batch_size=128),
                             start_relative=ANGLE_COLUMNS).fit(eps[:6], seed=0)
    assert model.needs_start
    model.save(tmp_path / "obs")
    cfg = json.loads((tmp_path / "obs" / "component.json").read_text())["config"]
    assert cfg["start_relative"] == [0, 1]
    loaded = load_observation(tmp_path / "obs")
    assert loaded.needs_start
    np.testing.assert_array_equal(loaded.start_base, model.start_base)
    ep = eps[7]
    g = ep.pose[0]
    np.testing.assert_array_equal(model.predict(ep.features, g), loaded.predict(ep.features, g))
    win = make_windows(ep.features, 5)
    gl = np.repeat(g[None], len(ep), 0)
    start = episode_starts([ep])
    want = loaded.predict_windows(win, gl, start)
    np.testing.assert_array_equal(want, loaded.predict(ep.features, g))
    t = loaded.torch_predict(torch.as_tensor(win), torch.as_tensor(gl), torch.as_tensor(start))
    np.testing.assert_allclose(t.numpy(), want, atol=1e-4)
    # the start row matters, and a missing one is a clear error, also through .net directly
    assert not np.allclose(loaded.predict_windows(win, gl, start + 0.05), want)
    with pytest.raises(ModelInputError, match="first row"):
        loaded.predict_windows(win, gl)
    with pytest.raises(ModelInputError, match="first row"):
        loaded.torch_predict(torch.as_tensor(win), torch.as_tensor(gl))
    with pytest.raises(ModelInputError, match="start"):
        loaded.predict_windows(win, gl, start[:3])
    with pytest.raises(ModelInputError, match="first row"):
        loaded.net(torch.as_tensor(win).float(), None)


def test_raw_model_saves_without_the_option(tmp_path):
    eps = synthetic_episodes(n=6, rows=20, seed=4)
    model = BACKENDS["mlp"](feature_set(7), 5, fit=FitConfig(epochs=1)).fit(eps, seed=0)
    model.save(tmp_path / "obs")
    cfg = json.loads((tmp_path / "obs" / "component.json").read_text())["config"]
    assert cfg["start_relative"] == []  # explicit in format version 2
    loaded = load_observation(tmp_path / "obs")
    assert not loaded.needs_start
    win = make_windows(eps[0].features, 5)
    np.testing.assert_array_equal(loaded.predict_windows(win), model.predict_windows(win))


def test_bad_columns_are_refused():
    with pytest.raises(ValueError, match="start_relative"):
        BACKENDS["mlp"](feature_set(7), 5, start_relative=(0, 6))


def test_train_relative_angles_modelset(tmp_path):
    eps = synthetic_episodes(n=24, rows=30, seed=5)
    models, report = train(TrainConfig(out=str(tmp_path / "m"), features=7, observation="mlp",
                                       epochs=2, relative_angles=True, progress=False),
                           episodes=eps)
    assert report["config"]["relative_angles"] is True
    assert report["motion"]["kept"] == "odometry"
    loaded = ModelSet.load(tmp_path / "m")
    assert loaded.observation.needs_start
    ep = eps[0]
    z, r = loaded.measure(ep.features)
    np.testing.assert_array_equal(z, models.measure(ep.features)[0])
    win = make_windows(ep.features, 5)[10]
    zt, rt = loaded.measure_window(win, start=ep.features[0])
    np.testing.assert_allclose(zt, z[10], atol=1e-4)  # float32 (batch-1 fused path)
    np.testing.assert_allclose(rt, r[10], rtol=1e-4)
    with pytest.raises(ModelInputError, match="first row"):
        loaded.measure_window(win)
    tz = loaded.torch_observe(torch.as_tensor(win[None]),
                              start=torch.tensor(ep.features[:1]))
    np.testing.assert_allclose(tz.numpy()[0], z[10], atol=1e-4)
    with pytest.raises(TrainingError, match="GP"):
        train(TrainConfig(features=7, observation="gp", relative_angles=True, progress=False),
              episodes=eps)


def test_online_paths_keep_the_start_row(tmp_path):
    from hapticpose.estimation.fusion import FusionConfig
    from hapticpose.estimation.observation_only import ObservationOnly
    from hapticpose.estimation.online_inputs import OnlineModelInputs

    eps = synthetic_episodes(n=24, rows=30, seed=6)
    models, _ = train(TrainConfig(features=7, observation="lstm", epochs=2, members=1,
                                  relative_angles=True, progress=False), episodes=eps)
    ep = eps[3]
    z, _ = models.measure(ep.features)
    obs = ObservationOnly(models)
    obs.reset()
    online = np.array([obs.step(row, None)[0] for row in ep.features])
    np.testing.assert_allclose(online, z, atol=1e-4)
    inputs = OnlineModelInputs(models, FusionConfig())
    fused = np.array([inputs.push(row, a).z for row, a in zip(ep.features, ep.action,
                                                               strict=True)])
    np.testing.assert_allclose(fused, z, atol=1e-4)
