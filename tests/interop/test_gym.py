"""`hapticpose/Hand-v0`: gymnasium's own checker, seeding, info["pose"], termination, truncation."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")


@pytest.fixture(scope="module")
def env():
    import hapticpose.gym  # noqa: F401 - registers the env

    e = gymnasium.make("hapticpose/Hand-v0", object="cyl30", max_steps=5)
    yield e
    e.close()


# The action space is the data's actuator increments, deliberately not rescaled to [-1, 1].
@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")
def test_passes_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    import hapticpose.gym as hg

    check_env(hg.HandEnv(object="cyl30", max_steps=5), skip_render_check=True)


def test_spaces_and_info(env):
    obs, info = env.reset(seed=3)
    assert obs.shape == (6,) and obs.dtype == np.float64
    assert env.observation_space.contains(obs)
    np.testing.assert_allclose(env.action_space.low, [-0.015, -0.015])
    np.testing.assert_allclose(env.action_space.high, [0.02, 0.02])
    assert info["pose"].shape == (3,) and np.isfinite(info["pose"]).all()
    assert 100 < info["pose"][1] < 190  # y along the fingers, mm


def test_same_seed_same_episode_and_truncation(env):
    def run(seed):  # noqa: ANN001, ANN202
        obs, info = env.reset(seed=seed)
        rows, poses = [obs], [info["pose"]]
        for _ in range(10):
            obs, reward, term, trunc, info = env.step(np.array([0.01, -0.01]))
            rows.append(obs)
            poses.append(info["pose"])
            assert reward == 0.0
            if term or trunc:
                break
        return np.array(rows), np.array(poses), term, trunc

    a, pa, term, trunc = run(7)
    b, pb, _, _ = run(7)
    c, _, _, _ = run(8)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pa, pb)
    assert not np.array_equal(a, c)
    assert trunc and not term and len(a) == 6  # max_steps=5


def test_terminates_on_overload():
    import hapticpose.gym as hg

    env = hg.HandEnv(object="cyl30", max_steps=400, goal_mm=(0.0, 140.0))
    env.reset(seed=0)
    for _ in range(400):  # closing both fingers as fast as allowed overloads the servos
        _, reward, term, trunc, info = env.step(env.action_space.high)
        assert reward <= 0.0
        if term or trunc:
            break
    assert term and not trunc
    assert info["end_reason"] in ("load", "drop")
    with pytest.raises(RuntimeError):
        env.step(env.action_space.high)
    env.close()


def test_bad_options_fail_early():
    import hapticpose.gym as hg

    with pytest.raises(Exception, match="unknown|valid"):
        hg.HandEnv(object="no_such_object")
    with pytest.raises(ValueError):
        hg.HandEnv(max_steps=0)


def test_importing_hapticpose_does_not_import_gymnasium():
    code = "import sys, hapticpose, hapticpose.cli; print('gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr
