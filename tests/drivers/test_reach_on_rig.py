"""``hapticpose reach --config HAND.toml``: the closed loop on the emulated hand, end to end.

The servos and the FlX pads are the emulators on ptys, reached through the real SDK and
pyserial; the models are a small set trained on synthetic episodes (the emulated readings are
not the training data, so what is checked is the loop, its outputs and the hand's safety, not
the accuracy).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from hapticpose.cli import main


@pytest.fixture(scope="module")
def small_models(tmp_path_factory):
    from hapticpose.estimation.training import TrainConfig, train
    from tests.models.synth import synthetic_episodes

    models, _ = train(TrainConfig(features=7, observation="lstm", epochs=2, members=1,
                                  progress=False),
                      episodes=synthetic_episodes(n=16, rows=30, seed=3))
    out = tmp_path_factory.mktemp("rig_models")
    models.save(out)
    return out


def _hand_toml(dxl, flx, tmp_path):
    from hapticpose._cli.hardware import EmulateConfig, _write_hand_toml

    toml = tmp_path / "hand.toml"
    _write_hand_toml(EmulateConfig("hand", protocol=dxl.protocol, write_config=str(toml)),
                     dxl.path, flx.path)
    text = toml.read_text().replace("latency_timer_ms = 1.0", "latency_timer_ms = 10.0")
    toml.write_text(text.replace("control_period_s = 0.05", "control_period_s = 0.02"))
    return toml


@pytest.mark.parametrize("protocol", [2.0], ids=["P2"])
@pytest.mark.parametrize("controller, extra", [
    ("hs", []),
    ("mpc-cov", ["--samples", "32", "--horizon", "3", "--gamma", "linear"]),
    ("mpc-cov", ["--samples", "32", "--horizon", "3"]),      # auto: the set's stream Γ
])
def test_reach_runs_the_closed_loop_on_the_emulated_hand(small_models, dxl, flx, tmp_path,
                                                         capsys, controller, extra):
    toml = _hand_toml(dxl, flx, tmp_path)
    out = tmp_path / "reach.json"
    rc = main(["reach", "--config", str(toml), "--models", str(small_models), "--controller",
               controller, "--goal", "3", "-2", "--first-pose", "0", "0", "5",
               "--max-steps", "6", "--json", str(out), *extra])
    assert rc == 0, capsys.readouterr().err
    s = json.loads(out.read_text())
    assert s["hand"] == "rig" and s["controller"] == controller and s["goal_mm"] == [3.0, -2.0]
    assert s["gamma"] == ("linear" if "linear" in extra else "stream")
    assert s["end"] in ("done", "budget", "drop", "load")
    assert 1 <= s["steps"] <= 6            # the grasp held for at least one step
    mean, cov = np.array(s["trajectory"]["mean"]), np.array(s["trajectory"]["cov"])
    assert mean.shape == (s["steps"] + 1, 3) and cov.shape == (s["steps"] + 1, 3, 3)
    assert np.isfinite(mean).all() and np.isfinite(cov).all()
    assert (np.linalg.eigvalsh(cov) > 0).all()
    assert np.array(s["trajectory"]["actions"]).shape == (s["steps"], 2)
    assert s["estimated_goal_error_mm"] == pytest.approx(np.hypot(*(mean[-1, :2] - [3, -2])))
    assert s["region95_radius_mm"] > 0 and s["provenance"]["versions"]["hapticpose"]
    # The fingers moved during the reach and were opened at its end (the goal registers are
    # back where the grasp started from: the calibrated offsets, at or below the contact).
    assert all(v <= spec.contact_position for v, spec in
               zip(dxl.goal_positions().values(), [sv.spec for sv in dxl.servos.values()],
                   strict=True))


@pytest.mark.parametrize("protocol", [2.0], ids=["P2"])
@pytest.mark.parametrize("args, msg", [
    (["--controller", "vs", "--goal", "1", "1"], "camera"),
    (["--controller", "hs"], "needs --goal"),
    (["--controller", "hs", "--goal", "1", "nan"], "finite"),
    (["--controller", "hs", "--goal", "1", "1", "--object", "cyl30"], "simulator"),
])
def test_reach_on_the_hand_refuses_bad_options_in_one_line(small_models, dxl, flx, tmp_path,
                                                           capsys, args, msg):
    toml = _hand_toml(dxl, flx, tmp_path)
    rc = main(["reach", "--config", str(toml), "--models", str(small_models), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and msg in err[0], err


def test_reach_without_object_or_config_is_a_one_line_error(small_models, capsys):
    rc = main(["reach", "--models", str(small_models), "--controller", "hs"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "--config" in err[0], err
