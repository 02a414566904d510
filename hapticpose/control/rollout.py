"""Batched torch rollouts of the learned models: m action sequences × H steps per control step.

The MPC controllers see the learned models only through `RolloutModel` (a small ABC), so they can
be tested on toy systems with known optima and run on a `ModelSet` through `ModelSetRolloutModel`
(`modelset_rollout`). Γ's linearisations are in `linearize`, the fused inference layers in
`hapticpose.estimation.inference.dense_forms`, the controllers' feature history in `feature_buffer`.

Shapes:
    buffer: (L, 6) the last L feature rows, oldest first, L = max(window, history + 1).
    actions: (m, H, 2) candidate action sequences (already within the bounds).
    features: (m, H, 6) predicted x_{t+1..t+H}.
    pose: (m, H, 3) Γ on the window ending at each predicted row ``[x_mm, y_mm, theta_rad]``.
    sigma: (m, H, 3) critic σ per axis (mm, mm, rad) at each predicted row.
    feature_var: (m, H, 6) accumulated transition variance of each predicted row (zeros when the
        transition model gives no uncertainty).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from hapticpose.estimation.lazy import lazy_exports

if TYPE_CHECKING:
    from hapticpose.control.linearize import GammaLinearization


class RolloutModel(abc.ABC):
    """What a rollout needs: a feature-space transition model, Γ and the critic, batched in torch.

    Attributes:
        window: observation window w (rows Γ and the critic read, oldest first).
        history: transition history k (the transition model reads k + 1 rows).
    """

    window: int
    history: int

    @abc.abstractmethod
    def transition(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Mean feature change: (B, k+1, 6), (B, 2) → (B, 6) x_{t+1} - x_t."""

    def transition_var(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """(B, 6) variance of the feature change, or ``None`` when the model has none."""
        return None

    def transition_with_var(self, history: torch.Tensor, action: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean and variance together (override when one model pass gives both)."""
        return self.transition(history, action), self.transition_var(history, action)

    @abc.abstractmethod
    def observe(self, window: torch.Tensor, glance: torch.Tensor | None = None) -> torch.Tensor:
        """Γ: (B, w, 6) (and (B, 3) glance for glance feature sets) → (B, 3) pose."""

    @abc.abstractmethod
    def critic_sigma(self, window: torch.Tensor, glance: torch.Tensor | None = None
                     ) -> torch.Tensor:
        """The critic: (B, w, 6) → (B, 3) per-axis σ of Γ's error (mm, mm, rad)."""

    def observe_float32(self, window: torch.Tensor, glance: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """Γ in full float32 (for finite differences); defaults to `observe`."""
        return self.observe(window, glance)

    def begin_episode(self, first_row: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Called by the controllers with the episode's first (6,) feature row.

        Models whose Γ takes inputs relative to it (``--relative-angles``) keep it; the default
        ignores it.
        """

    def row_gate(self):  # noqa: ANN201 - an OnlineGate
        """A fresh `hapticpose.estimation.gating.OnlineGate` for the controllers' feature rows.

        The same rule as the estimators' (the models' training envelope where they have one,
        else non-finite values only).
        """
        from hapticpose.estimation.gating import OnlineGate

        return OnlineGate(None)

    def advance_stream(self, row: np.ndarray, glance: np.ndarray | None = None) -> None:
        """Read the reach's newest (6,) feature row into the stateful Γ (``gamma_mode`` stream).

        Raises:
            ModelInputError: the models have no stateful Γ (the default).
        """
        from hapticpose.estimation.observation.windows import ModelInputError

        raise ModelInputError("these models have no stream Γ (train the set with "
                              "--stream-gamma), so --gamma stream is not available")

    def stream_pose(self) -> np.ndarray:
        """(3,) the stateful Γ's pose at the newest row read by `advance_stream`."""
        raise NotImplementedError

    def observe_stream(self, predicted: torch.Tensor, glance: torch.Tensor | None = None
                       ) -> torch.Tensor:
        """(m, H, 6) predicted rows → (m, H, 3) the stateful Γ continued from the newest row."""
        raise NotImplementedError

    def observe_rollout(self, traj: torch.Tensor, length: int, horizon: int,
                        glance: torch.Tensor | None = None) -> torch.Tensor:
        """(m, H, 3) Γ on the window ending at each predicted row of ``traj``.

        ``traj``: (m, L + H, 6) the buffer's L rows (the same in every sample) then the H
        predicted rows. The default unfolds the m × H windows and runs `observe` on them in
        chunks; a model may override it with a faster path that computes the same function.
        """
        m, w = traj.shape[0], self.window
        windows = traj.unfold(1, w, 1)[:, -horizon:].permute(0, 1, 3, 2).reshape(
            m * horizon, w, 6)
        g = None if glance is None else glance.reshape(1, 3).expand(m * horizon, 3)
        return _chunked(self.observe, windows, g).reshape(m, horizon, 3)

    @property
    def buffer_length(self) -> int:
        """Rows of feature history a rollout starts from: max(w, k + 1)."""
        return max(int(self.window), int(self.history) + 1)



@dataclass(frozen=True)
class RolloutResult:
    """Predictions of one batched rollout (shapes in the module docstring)."""

    features: torch.Tensor
    pose: torch.Tensor
    sigma: torch.Tensor
    feature_var: torch.Tensor


def rollout(model: RolloutModel, buffer: torch.Tensor, actions: torch.Tensor,
            glance: torch.Tensor | None = None, *, with_critic: bool = True,
            with_var: bool = False, linear_gamma: GammaLinearization | None = None,
            stream_gamma: bool = False) -> RolloutResult:
    """Propagate m action sequences H steps with the transition model; Γ and critic on every state.

    The transition model is called H times on batches of m (it is autoregressive); Γ and the critic
    are then called once each on all m × H predicted windows. With ``linear_gamma`` (a
    `linearize_observe` of the current window) Γ on the predicted windows is its first-order
    expansion, one matmul instead of m × H network passes; the critic is still evaluated exactly.

    Args:
        model: the models.
        buffer: (L, 6) current feature history, L = ``model.buffer_length``, oldest first.
        actions: (m, H, 2) action sequences.
        glance: (3,) the initial glance for glance feature sets, else ``None``.
        with_critic: skip the critic (sigma is zeros) when the cost does not use it.
        with_var: accumulate the transition variance (else feature_var is zeros).
        linear_gamma: linearised Γ to use instead of the network (``None``: the network).
        stream_gamma: Γ on the predicted rows is the model's stateful Γ continued from the
            reach's newest row (`RolloutModel.observe_stream`) instead of the window network.

    Returns:
        The `RolloutResult`.
    """
    length = model.buffer_length
    if buffer.ndim != 2 or buffer.shape != (length, 6):
        raise ValueError(f"buffer must have shape ({length}, 6), got {tuple(buffer.shape)}")
    if actions.ndim != 3 or actions.shape[2] != 2:
        raise ValueError(f"actions must have shape (m, H, 2), got {tuple(actions.shape)}")
    m, horizon, _ = actions.shape
    k1, w = model.history + 1, model.window
    with torch.inference_mode():
        traj = torch.empty((m, length + horizon, 6), dtype=buffer.dtype)
        traj[:, :length] = buffer
        var = torch.zeros((m, horizon, 6), dtype=buffer.dtype)
        for tau in range(horizon):
            end = length + tau
            hist = traj[:, end - k1:end]
            a = actions[:, tau]
            if with_var:
                delta, v = model.transition_with_var(hist, a)
            else:
                delta, v = model.transition(hist, a), None
            torch.add(traj[:, end - 1], delta, out=traj[:, end])
            if v is not None and tau:
                torch.add(var[:, tau - 1], v, out=var[:, tau])
            elif v is not None:
                var[:, 0] = v
        # (m, L+H-w+1, 6, w) sliding windows; the last H end at the predicted rows.
        windows = traj.unfold(1, w, 1)[:, -horizon:].permute(0, 1, 3, 2).reshape(m * horizon, w, 6)
        g = None if glance is None else glance.reshape(1, 3).expand(m * horizon, 3)
        if stream_gamma:
            pose = model.observe_stream(traj[:, length:], glance)
        elif linear_gamma is None:
            pose = model.observe_rollout(traj, length, horizon, glance)
        else:
            pose = linear_gamma(windows.float()).reshape(m, horizon, 3)
        if with_critic:
            # the critic is an MLP: one call on all m × H windows (chunks only add op overhead)
            sigma = model.critic_sigma(windows, g).reshape(m, horizon, 3)
        else:
            sigma = torch.zeros((m, horizon, 3), dtype=buffer.dtype)
    return RolloutResult(features=traj[:, length:], pose=pose, sigma=sigma, feature_var=var)


#: Windows per network call of Γ in `rollout`: chunks that fit the cache beat one large call.
ROLLOUT_CHUNK = 2048


def _chunked(fn, windows: torch.Tensor, glance: torch.Tensor | None) -> torch.Tensor:
    """``fn(windows, glance)`` over row chunks of `ROLLOUT_CHUNK`, concatenated."""
    n = windows.shape[0]
    if n <= ROLLOUT_CHUNK:
        return fn(windows, glance)
    return torch.cat([fn(windows[i:i + ROLLOUT_CHUNK],
                         None if glance is None else glance[i:i + ROLLOUT_CHUNK])
                      for i in range(0, n, ROLLOUT_CHUNK)])


# names that moved to the sibling modules, still importable from here
__getattr__, _ = lazy_exports(__name__, {
    "hapticpose.control.modelset_rollout": ("ModelSetRolloutModel",),
    "hapticpose.estimation.inference.dense_forms": ("DenseDeltaEnsemble", "FoldedWindowMLP"),
    "hapticpose.control.linearize": ("GammaLinearization", "linearize_observe",
                                     "observe_jacobian"),
    "hapticpose.control.feature_buffer": ("FeatureBuffer",),
})
