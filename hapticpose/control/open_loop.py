"""Open loop (OL): the MPC-Critic plan made once from the mean initial grasp, executed blind.

At `reset` the planner runs in imagination: from the mean initial grasp features (averaged over
training episodes), each planned action advances the features with the transition model's mean and
the belief is Γ on the imagined window; planning stops when Γ says the goal is reached or the step
budget runs out. `act` then replays the plan and ignores features and belief.
"""

from __future__ import annotations

import numpy as np
import torch

from hapticpose.control.base import Controller
from hapticpose.control.rollout import RolloutModel


class OpenLoop(Controller):
    """OL.

    Args:
        planner: the controller that plans (the MPC-Critic, `RandomShootingMPC`).
        model: the learned models the imagination runs on.
        initial_features: (6,) mean initial grasp features.
        max_steps: longest plan.
    """

    def __init__(self, planner: Controller, model: RolloutModel, initial_features: np.ndarray,
                 max_steps: int = 100):
        f = np.asarray(initial_features, dtype=np.float64)
        if f.shape != (6,):
            raise ValueError(f"initial_features must have shape (6,), got {f.shape}")
        self.planner = planner
        self.model = model
        self.initial_features = f
        self.max_steps = int(max_steps)
        self.plan: list[np.ndarray] = []
        self._next = 0

    def reset(self, goal_mm: np.ndarray, glance: np.ndarray | None = None) -> None:
        """See `Controller.reset`."""
        self.planner.reset(goal_mm, glance)
        g = None if glance is None else torch.as_tensor(
            np.asarray(glance, dtype=np.float32)).reshape(1, 3)
        length = self.model.buffer_length
        rows = np.repeat(self.initial_features[None], length, axis=0)
        eye = np.eye(3)
        self.plan, self._next = [], 0
        self.model.begin_episode(self.initial_features)
        for _ in range(self.max_steps):
            buf = torch.as_tensor(rows, dtype=torch.float32)
            with torch.inference_mode():
                belief = self.model.observe(buf[-self.model.window:].unsqueeze(0), g)[0]
            mean = belief.numpy().astype(np.float64)
            if self.planner.done(mean, eye):
                break
            a = self.planner.act(rows[-1], mean, eye)
            self.plan.append(a)
            with torch.inference_mode():
                delta = self.model.transition(buf[-(self.model.history + 1):].unsqueeze(0),
                                              torch.as_tensor(a, dtype=torch.float32)[None])[0]
            rows = np.concatenate([rows[1:], (rows[-1] + delta.numpy())[None]], axis=0)

    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """See `Controller.act`."""
        if self._next >= len(self.plan):
            return np.zeros(2)
        a = self.plan[self._next]
        self._next += 1
        return a

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """See `Controller.done`."""
        return self._next >= len(self.plan)
