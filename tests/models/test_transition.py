"""Transition backends (MLP, LSTM, GP): known-answer recovery, uncertainty, save/load, errors."""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.data.episode import Episode
from hapticpose.estimation.observation.base import ModelFileError
from hapticpose.estimation.observation.nets import FitConfig
from hapticpose.estimation.transition import BACKENDS, load_transition, transition_samples
from hapticpose.estimation.transition.gp import GPTransitionConfig

#: The known dynamics: each feature moves by a fixed linear map of the action.
GAIN = np.array([[1.0, 0.0], [0.0, 1.0], [40.0, 0.0], [0.0, -40.0], [20.0, 20.0], [0.0, 30.0]])


def _episodes(n: int = 16, rows: int = 60, seed: int = 0, noise: float = 0.0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        action = rng.uniform(-0.015, 0.02, size=(rows, 2))
        feats = np.zeros((rows, 6))
        feats[0] = [0.25, 0.25, -60.0, 60.0, 0.0, 40.0] + rng.normal(0, [0.02, 0.02, 5, 5, 5, 5])
        for t in range(rows - 1):
            feats[t + 1] = feats[t] + GAIN @ action[t] + rng.normal(0, noise, 6) * [
                1e-4, 1e-4, 0.05, 0.05, 0.05, 0.05]
        eps.append(Episode(name=f"tr/ep{i}", object="synth", time=np.arange(rows) * 0.1,
                           features=feats, action=action, pose=np.zeros((rows, 3)),
                           end_reason="drop" if i % 2 else "ok"))
    return eps


def _model(backend: str):  # noqa: ANN202
    if backend == "gp":
        return BACKENDS["gp"](2, GPTransitionConfig(support_rows=400, hyper_rows=200))
    return BACKENDS[backend](2, fit=FitConfig(epochs=60, batch_size=128, lr=3e-3,
                                              weight_decay=0.0, patience=10))


@pytest.fixture(scope="module", params=["mlp", "lstm", "gp"])
def fitted(request):
    train, val = _episodes(16, seed=0, noise=1.0), _episodes(4, seed=1, noise=1.0)
    return request.param, _model(request.param).fit(train, seed=3, validation=val)


def test_recovers_known_dynamics(fitted):
    """One-step error well below the zero-change baseline on held-out episodes."""
    backend, model = fitted
    hist, act, delta = transition_samples(_episodes(4, seed=2, noise=1.0), 2)
    mean, var = model.predict_delta(hist, act)
    assert mean.shape == var.shape == delta.shape
    assert np.all(var > 0)
    rmse = np.sqrt(np.mean((mean - delta) ** 2, axis=0))
    zero = np.sqrt(np.mean(delta ** 2, axis=0))
    assert np.all(rmse < 0.35 * zero), (backend, rmse / zero)


def test_variance_is_roughly_calibrated(fitted):
    backend, model = fitted
    hist, act, delta = transition_samples(_episodes(4, seed=5, noise=1.0), 2)
    mean, var = model.predict_delta(hist, act)
    z2 = np.mean((mean - delta) ** 2 / var, axis=0)
    assert np.all(z2 < 5.0) and np.all(z2 > 0.05), (backend, z2)


def test_drop_rows_trimmed():
    eps = _episodes(2, rows=20)
    hist, _, _ = transition_samples(eps, 2)
    # episode 0 ends "ok" (19 transitions), episode 1 "drop" (3 rows trimmed: 16 transitions)
    assert hist.shape[0] == 19 + 16


def test_save_load_identical_and_backend_checked(fitted, tmp_path):
    backend, model = fitted
    model.save(tmp_path / "t")
    again = load_transition(tmp_path / "t")
    assert type(again) is type(model)
    hist, act, _ = transition_samples(_episodes(2, seed=9), 2)
    a, b = model.predict_delta(hist, act), again.predict_delta(hist, act)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    other = "gp" if backend != "gp" else "mlp"
    with pytest.raises(ModelFileError, match="transition model"):
        BACKENDS[other].load(tmp_path / "t")


def test_shape_errors(fitted):
    from hapticpose.estimation.observation.windows import ModelInputError

    _, model = fitted
    with pytest.raises(ModelInputError):
        model.predict_delta(np.zeros((4, 2, 6)), np.zeros((4, 2)))
    with pytest.raises(ModelInputError):
        model.predict_delta(np.zeros((4, 3, 6)), np.zeros((3, 2)))


def test_seeded_determinism():
    train = _episodes(6, seed=0, noise=1.0)
    for backend in ("lstm", "gp"):
        a = _model(backend)
        b = _model(backend)
        if backend != "gp":
            a.fit_config.epochs = b.fit_config.epochs = 3
        a.fit(train, seed=1)
        b.fit(train, seed=1)
        hist, act, _ = transition_samples(train[:1], 2)
        np.testing.assert_array_equal(a.predict_delta(hist, act)[0], b.predict_delta(hist, act)[0])
