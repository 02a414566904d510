"""Closed loop in the simulator: a few goals with small m on quickly trained models (slow)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def sim_models(tmp_path_factory):
    from hapticpose.data import EpisodeStore
    from hapticpose.drivers.sim.collect import CollectConfig, iter_episodes
    from hapticpose.estimation.training import TrainConfig, train

    root = tmp_path_factory.mktemp("sim")
    eps = list(iter_episodes(CollectConfig(object_name="cyl30", episodes=40, seed=7,
                                           progress=False)))
    EpisodeStore(root / "data").write(eps)
    train(TrainConfig(data=[str(root / "data")], out=str(root / "models"), features=7,
                      observation="mlp", transition="mlp", epochs=15, progress=False))
    return root / "models", root / "data"


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["mpc-cov", "mpc-critic"])
def test_goal_distance_shrinks_in_the_simulator(sim_models, controller):
    from hapticpose.control.reach import ReachConfig, reach

    models, data = sim_models
    summary, outcomes = reach(ReachConfig(models=models, object_name="cyl30", goals=4,
                                          controller=controller, samples=128, max_steps=80,
                                          workspace_data=(data,)), progress=False)
    assert summary["goals"] == 4
    start = np.array([o.start_error_mm for o in outcomes])
    final = np.array([o.goal_error_mm for o in outcomes])
    # On average the true distance to the goal must shrink clearly (not just wander).
    assert final.mean() < 0.7 * start.mean(), (start, final)
    for o in outcomes:
        assert np.all(o.actions >= -0.015 - 1e-9) and np.all(o.actions <= 0.02 + 1e-9)


@pytest.mark.slow
def test_bf16_rollout_agrees_with_float32(sim_models):
    import torch

    from hapticpose.control.rollout import ModelSetRolloutModel, rollout
    from hapticpose.data import load_episodes
    from hapticpose.estimation.models import ModelSet

    models_dir, data = sim_models
    ms = ModelSet.load(models_dir)
    ep = load_episodes([data]).episodes[0]
    buf = torch.tensor(ep.features[:5], dtype=torch.float32)
    acts = torch.rand((256, 10, 2), generator=torch.Generator().manual_seed(0)) * 0.035 - 0.015
    m32, m16 = ModelSetRolloutModel(ms), ModelSetRolloutModel(ms, bf16=True)
    for m in (m32, m16):
        m.begin_episode(ep.features[0])          # the default Γ is start-relative
    r32 = rollout(m32, buf, acts, with_var=True)
    r16 = rollout(m16, buf, acts, with_var=True)
    # float32 Γ through the same windows as torch_observe
    win = buf.unsqueeze(0)
    start = torch.tensor(ep.features[:1], dtype=torch.float32)
    torch.testing.assert_close(m32.observe(win), ms.torch_observe(win, start=start))
    pos_err = (r32.pose[..., :2] - r16.pose[..., :2]).abs()
    assert float(pos_err.median()) < 0.3 and float(pos_err.max()) < 2.0
    assert float((r32.sigma - r16.sigma).abs().max()) < 0.1 * float(r32.sigma.abs().max())


@pytest.mark.slow
def test_mpc_cov_at_its_defaults_reaches_goals_with_set_7(sim_models):
    """Set 7 (no glance: the belief never fits the tolerance): every option at its default,
    MPC-cov must stop by itself and succeed on most of a few goals."""
    from hapticpose.control.reach import ReachConfig, reach

    models, data = sim_models
    summary, outcomes = reach(ReachConfig(models=models, object_name="cyl30", goals=4,
                                          controller="mpc-cov", seed=3,
                                          workspace_data=(data,)), progress=False)
    assert summary["ends"].get("budget", 0) <= 1, summary["ends"]
    assert summary["success_rate"] >= 0.5, [(o.end, o.goal_error_mm) for o in outcomes]


@pytest.mark.slow
def test_an_interrupted_reach_run_keeps_the_reaches_it_finished(sim_models, tmp_path,
                                                                monkeypatch, capsys):
    """Ctrl-C in the third reach: --json holds the two finished ones, exit status 130."""
    import json

    from hapticpose.cli import main
    from hapticpose.control import runner

    models, data = sim_models
    real, calls = runner.run_reach, []

    def third_interrupted(*a, **k):  # noqa: ANN002, ANN003, ANN202
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(runner, "run_reach", third_interrupted)
    out = tmp_path / "reach.json"
    assert main(["reach", "--models", str(models), "--object", "cyl30", "--goals", "5",
                 "--controller", "hs", "--data", str(data), "--max-steps", "20",
                 "--json", str(out)]) == 130
    report = json.loads(out.read_text())
    assert report["interrupted"] is True and report["goals"] == 2 and report["goals_asked"] == 5
    assert len(report["reaches"]) == 2
    assert "the run stopped after 2 of 5 reaches" in capsys.readouterr().err
