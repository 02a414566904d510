"""The simulated hand as a Gymnasium environment; importing this module registers it.

    import gymnasium as gym
    import hapticpose.gym  # registers "hapticpose/Hand-v0"

    env = gym.make("hapticpose/Hand-v0", object="cyl30", max_steps=200)
    obs, info = env.reset(seed=0)          # obs: (6,) [q1, q2, L1, L2, F1, F2]
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    info["pose"]                           # (3,) true [x_mm, y_mm, theta_rad]

Each ``reset`` grasps the object anew in a fresh `SimHand` seeded from the env's generator, so
``reset(seed=s)`` followed by the same actions gives the same episode. An episode terminates when
the object drops or a servo overloads (``info["end_reason"]`` ``drop`` / ``load``) and is
truncated after ``max_steps`` steps. The reward is 0 unless a goal is given
(``goal_mm=(x, y)``): then it is minus the true position's distance to it, in mm.

A top-level module (it wraps a driver, and nothing inside the package imports it), so
``import hapticpose`` does not import gymnasium or MuJoCo.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from hapticpose.drivers.base import EpisodeEnded, Hand

ENV_ID = "hapticpose/Hand-v0"

#: Observation bounds, in the published data's units: q normalised servo position 0..1; loads and
#: FlX counts within ±1023 (10-bit servo load magnitude, 10-bit ADC relative to the start).
#: Readings are clipped into them (the simulator stays well inside: its overload stop is 175).
OBSERVATION_LOW = np.array([0.0, 0.0, -1023.0, -1023.0, -1023.0, -1023.0])
OBSERVATION_HIGH = np.array([1.0, 1.0, 1023.0, 1023.0, 1023.0, 1023.0])


class HandEnv(gymnasium.Env):
    """`SimHand` behind the Gymnasium API.

    Args:
        object: simulated object name (``cyl30``, ... see ``hapticpose sim objects``).
        max_steps: truncate after this many steps (≥ 1).
        goal_mm: optional (2,) goal ``[x_mm, y_mm]``; the reward is then −distance in mm.
        render_mode: only ``None`` (use the Rerun view or plots to look at episodes).

    Observation: (6,) float64 ``[q1, q2, L1, L2, F1, F2]`` within
    [`OBSERVATION_LOW`, `OBSERVATION_HIGH`]. Action: (2,) float64 actuator set-point increments
    within the data's bounds, `Hand.action_low` .. `Hand.action_high`.
    """

    metadata = {"render_modes": []}

    def __init__(self, object: str = "cyl30", max_steps: int = 200,  # noqa: A002 - gym kwarg
                 goal_mm: tuple[float, float] | None = None, render_mode: str | None = None):
        from hapticpose.drivers.sim.objects import object_spec

        object_spec(object)  # unknown names fail here, with the list of valid ones
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (only None)")
        self.object_name = object
        self.max_steps = int(max_steps)
        self.goal_mm = None if goal_mm is None else np.asarray(goal_mm, dtype=np.float64)
        if self.goal_mm is not None and self.goal_mm.shape != (2,):
            raise ValueError(f"goal_mm must be (x, y), got {goal_mm!r}")
        self.render_mode = render_mode
        self.observation_space = spaces.Box(OBSERVATION_LOW, OBSERVATION_HIGH, dtype=np.float64)
        self.action_space = spaces.Box(Hand.action_low.astype(np.float64),
                                       Hand.action_high.astype(np.float64), dtype=np.float64)
        self._hand = None
        self._steps = 0

    def _obs(self, features: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(features, dtype=np.float64), OBSERVATION_LOW, OBSERVATION_HIGH)

    def _info(self, sample: Any) -> dict[str, Any]:
        return {"pose": self._hand.true_pose(), "time": float(sample.time),
                "end_reason": self._hand.end_reason, "setpoint": self._hand.setpoint}

    def _reward(self, pose: np.ndarray) -> float:
        if self.goal_mm is None:
            return 0.0
        return -float(np.linalg.norm(pose[:2] - self.goal_mm))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Grasp the object in a fresh simulator seeded from the env's generator."""
        from hapticpose.drivers.sim.sim_hand import SimHand

        super().reset(seed=seed)
        if self._hand is not None:
            self._hand.close()
        self._hand = SimHand(self.object_name, seed=int(self.np_random.integers(2**63 - 1)))
        sample = self._hand.grasp()
        self._steps = 0
        return self._obs(sample.features), self._info(sample)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one actuator increment (clipped to the bounds) for one control step."""
        if self._hand is None or self._hand.end_reason is not None:
            raise RuntimeError("call reset() before step() (and after the episode ended)")
        terminated = False
        try:
            sample = self._hand.apply(np.asarray(action, dtype=np.float64))
        except EpisodeEnded:
            sample = self._hand.read()
            terminated = True
        self._steps += 1
        truncated = not terminated and self._steps >= self.max_steps
        info = self._info(sample)
        if truncated:
            self._hand.release()
        return self._obs(sample.features), self._reward(info["pose"]), terminated, truncated, \
            info

    def close(self) -> None:
        """Free the simulator."""
        if self._hand is not None:
            self._hand.close()
            self._hand = None


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="hapticpose.gym:HandEnv")
