"""``hapticpose train / estimate / evaluate`` end to end on a small synthetic store."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.data import EpisodeStore
from tests.models.synth import synthetic_episodes


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    EpisodeStore(root / "eps").write(synthetic_episodes(n=20, rows=40, seed=7))
    return root / "eps"


def test_train_evaluate_estimate(store, tmp_path, capsys):
    models = tmp_path / "m"
    assert main(["train", "--data", str(store), "--features", "7", "--observation", "mlp",
                 "--epochs", "3", "--seed", "1", "--out", str(models)]) == 0
    assert (models / "manifest.json").is_file()
    js = tmp_path / "ev.json"
    assert main(["evaluate", "--models", str(models), "--data", str(store), "--estimators",
                 "observation", "--json", str(js), "--plots", str(tmp_path / "plots")]) == 0
    res = json.loads(js.read_text())
    manifest = json.loads((models / "manifest.json").read_text())
    n_test = len(manifest["data"]["roles"]["test"])
    assert res["episodes"] == n_test and res["excluded"] == 20 - n_test
    assert res["features"] == 7
    assert set(res["results"]["observation"]) == {
        "position_rmse_mm", "position_rmse_per_axis_mm", "orientation_rmse_deg", "nees",
        "coverage95", "coverage95_position", "coverage95_orientation", "loglik",
        "sigma_spearman", "sigma_ratio_top_bottom_fifth", "ms_per_step", "gated_rows",
        "within_episode_rmse_mm"}
    assert list((tmp_path / "plots" / "observation").glob("*.png"))
    out = tmp_path / "est.npz"
    assert main(["estimate", "--models", str(models), "--data", str(store), "--estimator",
                 "observation", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert z["source"].shape == (20,)
        assert z["offsets"].dtype == np.int64 and z["offsets"][-1] == 20 * 40
        assert z["mean"].shape == (800, 3) and z["cov"].shape == (800, 3, 3)


def test_clear_errors(store, tmp_path, capsys):
    assert main(["evaluate", "--models", str(tmp_path / "none"), "--data", str(store)]) == 1
    assert "not a directory" in capsys.readouterr().err
    # out-of-range numbers are command-line errors, exit 2 (docs/reliability.md)
    assert main(["train", "--data", str(store), "--features", "12", "--out",
                 str(tmp_path / "x")]) == 2
    assert "argument --features: must be between 1 and 9, got 12" in capsys.readouterr().err
    assert main(["train", "--data", str(store), "--members", "-1", "--out",
                 str(tmp_path / "y")]) == 2
    assert "argument --members: must be at least 0" in capsys.readouterr().err
    # a bad calibration option stops train before any training, with nothing written
    assert main(["train", "--data", str(store), "--crossfit-pooling", "mean", "--out",
                 str(tmp_path / "z")]) == 1
    assert "crossfit_pooling must be one of episodes, pooled, got 'mean'" in \
        capsys.readouterr().err
    assert not (tmp_path / "z").exists()


@pytest.mark.parametrize("transition", ["lstm", "gp"])
def test_train_other_transition_backends(store, tmp_path, transition):
    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.transition import BACKENDS

    models = tmp_path / transition
    assert main(["train", "--data", str(store), "--features", "5", "--observation", "mlp",
                 "--transition", transition, "--epochs", "2", "--out", str(models)]) == 0
    loaded = ModelSet.load(models)
    assert isinstance(loaded.transition, BACKENDS[transition])
    ep = synthetic_episodes(n=1, rows=12, seed=99)[0]
    hist = np.stack([ep.features[i:i + 3] for i in range(9)])
    mean, var = loaded.transition.predict_delta(hist, ep.action[2:11])
    assert mean.shape == (9, 6) and np.all(var > 0)
