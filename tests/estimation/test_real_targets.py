"""Issue-4 targets as a regression test on the published cyl30 data (slow, real data).

Trains a small set-7 model (MLP Γ, one member, capped epochs) on the seed-0 episode-wise split
and checks, on the test role, that every fusing estimator beats the observation model alone and
that their 95% regions are honest. The full-size figures (LSTM ensemble) are in the issue report;
this smaller model must still show the same qualitative result.
"""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.estimation.evaluation import EvaluateConfig, evaluate
from hapticpose.estimation.training import TrainConfig, train


@pytest.fixture(scope="module")
def cyl30_models(real_data_dir, tmp_path_factory):
    import torch

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("cyl30_set7")
    cfg = TrainConfig(data=[str(real_data_dir / "rollout_plans" / "cyl30")], out=str(out),
                      object="cyl30", features=7, observation="mlp", seed=0, epochs=40,
                      members=1)
    train(cfg)
    return out, real_data_dir / "rollout_plans" / "cyl30"


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.parametrize("glance", [False, True])
def test_fusion_beats_observation_with_honest_uncertainty(cyl30_models, glance):
    models, data = cyl30_models
    res = evaluate(EvaluateConfig(models=str(models), data=[str(data)], glance=glance,
                                  estimators=["observation", "pf", "fixed-lag", "smoother"],
                                  progress=False))
    r = res["results"]
    obs = r["observation"]["position_rmse_mm"]
    for name in ("pf", "fixed-lag", "smoother"):
        assert r[name]["position_rmse_mm"] < 0.95 * obs, (name, r[name], obs)
        assert 0.85 <= r[name]["coverage95"] <= 0.99, (name, r[name])
        assert 1.5 <= r[name]["nees"] <= 6.0, (name, r[name])
    assert np.isfinite([m["ms_per_step"] for m in r.values()]).all()
