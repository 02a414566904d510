"""Batched torch rollouts of the learned models: m action sequences × H steps per control step.

The MPC controllers see the learned models only through `RolloutModel` (a small ABC), so they can
be tested on toy systems with known optima and run on a `ModelSet` through `ModelSetRolloutModel`.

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
from typing import Any

import numpy as np
import torch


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

    @property
    def buffer_length(self) -> int:
        """Rows of feature history a rollout starts from: max(w, k + 1)."""
        return max(int(self.window), int(self.history) + 1)


class ModelSetRolloutModel(RolloutModel):
    """`RolloutModel` over a trained `hapticpose.estimation.models.ModelSet` (its torch functions).

    With ``bf16=True`` the networks run under bfloat16 autocast (AMX/AVX-512-BF16 matmuls are
    about 4× faster than float32 here), while the state stays float32: the rollout accumulates
    feature deltas in float32, and Γ's output is decoded to millimetres in float32 (a bfloat16
    pose would be quantised to 1 mm at y ≈ 130 mm). `tests/control` checks bf16 against float32.

    Args:
        models: a loaded ModelSet (duck-typed: ``window``, ``history``, ``torch_transition``,
            ``torch_observe``, ``torch_critic_sigma`` and optionally ``torch_transition_std``).
        bf16: run the networks in bfloat16 autocast.
    """

    def __init__(self, models: Any, bf16: bool = False):
        self.models = models
        self.window = int(models.window)
        self.history = int(models.history)
        self.uses_glance = bool(getattr(models.feature_set, "glance", False))
        self._has_std = callable(getattr(models, "torch_transition_std", None))
        self.bf16 = bool(bf16)
        self.fused = FusedDeltaEnsemble.try_build(
            getattr(models, "transition", None), torch.bfloat16 if self.bf16 else torch.float32)
        obs = getattr(models, "observation", None)
        # Neural Γ (net + pose coder) can be decoded in float32 after a bf16 network pass.
        self._net_observe = obs is not None and hasattr(obs, "net") and hasattr(obs, "coder")

    def _autocast(self):  # noqa: ANN202
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16)

    def transition(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """See `RolloutModel.transition`."""
        if self.fused is not None:
            return self.fused(history, action)[0]
        with self._autocast():
            return self.models.torch_transition(history, action).float()

    def transition_var(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """See `RolloutModel.transition_var`."""
        if not self._has_std:
            return None
        with self._autocast():
            std = self.models.torch_transition_std(history, action)
        return None if std is None else std.float() ** 2

    def transition_with_var(self, history: torch.Tensor, action: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """See `RolloutModel.transition_with_var`."""
        # ModelSet's torch_transition and torch_transition_std each run the whole ensemble;
        # its transition model's torch_predict returns both from one pass.
        if self.fused is not None:
            return self.fused(history, action)
        inner = getattr(getattr(self.models, "transition", None), "torch_predict", None)
        if callable(inner):
            with self._autocast():
                mean, var = inner(history, action)
            return mean.float(), var.float()
        return super().transition_with_var(history, action)

    def observe(self, window: torch.Tensor, glance: torch.Tensor | None = None) -> torch.Tensor:
        """See `RolloutModel.observe`."""
        if self.bf16 and self._net_observe:
            return self._observe_bf16(window, glance if self.uses_glance else None)
        with self._autocast():
            if self.uses_glance:
                return self.models.torch_observe(window, glance).float()
            return self.models.torch_observe(window).float()

    def _observe_bf16(self, window: torch.Tensor, glance: torch.Tensor | None) -> torch.Tensor:
        from hapticpose.estimation.observation.neural import torch_encode_glance

        obs = self.models.observation
        with torch.no_grad():
            extra = None if glance is None else torch_encode_glance(glance.float())
            with self._autocast():
                out = obs.net(window.float(), extra)
            out = out.float()
            # Γ's decoding (NeuralObservationModel.torch_predict), kept in float32.
            xy = out[:, :2] * torch.as_tensor(obs.coder.xy_scale, dtype=torch.float32) + \
                torch.as_tensor(obs.coder.xy_mean, dtype=torch.float32)
            th = torch.atan2(out[:, 3], out[:, 2])
            pose = torch.cat([xy, th[:, None]], dim=-1)
            if glance is not None:
                pose = pose + glance.float()
                pose[:, 2] = torch.remainder(pose[:, 2] + np.pi, 2 * np.pi) - np.pi
        return pose

    def critic_sigma(self, window: torch.Tensor, glance: torch.Tensor | None = None
                     ) -> torch.Tensor:
        """See `RolloutModel.critic_sigma`."""
        with self._autocast():
            if self.uses_glance:
                return self.models.torch_critic_sigma(window, glance).float()
            return self.models.torch_critic_sigma(window).float()


class FusedDeltaEnsemble:
    """The MLP transition ensemble evaluated with one batched matmul per layer over its members.

    `MLPTransition.torch_predict` loops over E member networks (about 20 small ops each); at
    B = 1000 the op overhead, not the arithmetic, dominates a rollout. This evaluates the same
    members (their own weights, their shared input standardisation) as (E, B, ·) `baddbmm`s and
    combines them exactly as `MLPTransition.torch_predict` does (mean of member means; mean
    member variance plus the members' spread). Built only when the members have that structure
    (Linear/ReLU/Dropout bodies, identical standardisation); `tests/control` checks it against
    ``torch_predict``.
    """

    _STATS = ("diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale")

    def __init__(self, transition: Any, dtype: torch.dtype = torch.float32):
        members = list(transition.members)
        first = members[0]
        self.columns = first.columns
        self.stats = {k: getattr(first, k).float() for k in self._STATS}
        self.delta_scale = torch.as_tensor(np.asarray(transition.delta_scale), dtype=torch.float32)
        self.dtype = dtype
        self.layers: list[tuple[torch.Tensor, torch.Tensor] | None] = []
        bodies = [list(m.body) for m in members]
        for layer_group in zip(*bodies, strict=True):
            kind = type(layer_group[0])
            if kind is torch.nn.Linear:
                w = torch.stack([m.weight.detach().T for m in layer_group]).to(dtype)
                b = torch.stack([m.bias.detach()[None] for m in layer_group]).to(dtype)
                self.layers.append((w, b))
            elif kind is torch.nn.ReLU:
                self.layers.append(None)
            elif kind is not torch.nn.Dropout:
                raise TypeError(f"unsupported layer {kind.__name__}")

    @classmethod
    def try_build(cls, transition: Any, dtype: torch.dtype = torch.float32
                  ) -> FusedDeltaEnsemble | None:
        """The fused ensemble, or ``None`` when ``transition`` is not an MLP ensemble like that."""
        members = getattr(transition, "members", None)
        if not members or not hasattr(transition, "delta_scale"):
            return None
        try:
            first = members[0]
            for m in members[1:]:
                for k in cls._STATS + ("columns",):
                    if not torch.equal(getattr(m, k), getattr(first, k)):
                        return None
            if any(m.training for m in members):
                return None
            return cls(transition, dtype)
        except (AttributeError, TypeError, ValueError):
            return None

    def __call__(self, history: torch.Tensor, action: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, k+1, 6), (B, 2) → (mean (B, 6), var (B, 6)) float32."""
        st = self.stats
        with torch.no_grad():
            h = history.float().index_select(-1, self.columns)
            diff = ((h[:, 1:] - h[:, :-1]) - st["diff_mean"]) / st["diff_scale"]
            cur = (h[:, -1] - st["cur_mean"]) / st["cur_scale"]
            act = (action.float() - st["act_mean"]) / st["act_scale"]
            x = torch.cat([diff.reshape(h.shape[0], -1), cur, act], dim=-1).to(self.dtype)
            x = x.unsqueeze(0).expand(len(self.layers) and self.layers[0][0].shape[0], -1, -1)
            for layer in self.layers:
                x = torch.relu(x) if layer is None else torch.baddbmm(layer[1], x, layer[0])
            outs = x.float()
            means = outs[..., :6] * self.delta_scale
            var = (torch.exp(outs[..., 6:]) * self.delta_scale ** 2).mean(0) + \
                means.var(0, unbiased=False)
            return means.mean(0), var


@dataclass(frozen=True)
class RolloutResult:
    """Predictions of one batched rollout (shapes in the module docstring)."""

    features: torch.Tensor
    pose: torch.Tensor
    sigma: torch.Tensor
    feature_var: torch.Tensor


def rollout(model: RolloutModel, buffer: torch.Tensor, actions: torch.Tensor,
            glance: torch.Tensor | None = None, *, with_critic: bool = True,
            with_var: bool = False) -> RolloutResult:
    """Propagate m action sequences H steps with the transition model; Γ and critic on every state.

    The transition model is called H times on batches of m (it is autoregressive); Γ and the critic
    are then called once each on all m × H predicted windows.

    Args:
        model: the models.
        buffer: (L, 6) current feature history, L = ``model.buffer_length``, oldest first.
        actions: (m, H, 2) action sequences.
        glance: (3,) the initial glance for glance feature sets, else ``None``.
        with_critic: skip the critic (sigma is zeros) when the cost does not use it.
        with_var: accumulate the transition variance (else feature_var is zeros).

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
        acc = torch.zeros((m, 6), dtype=buffer.dtype)
        for tau in range(horizon):
            end = length + tau
            hist = traj[:, end - k1:end]
            a = actions[:, tau]
            if with_var:
                delta, v = model.transition_with_var(hist, a)
            else:
                delta, v = model.transition(hist, a), None
            traj[:, end] = traj[:, end - 1] + delta
            if v is not None:
                acc = acc + v
                var[:, tau] = acc
        # (m, L+H-w+1, 6, w) sliding windows; the last H end at the predicted rows.
        windows = traj.unfold(1, w, 1)[:, -horizon:].permute(0, 1, 3, 2).reshape(m * horizon, w, 6)
        g = None if glance is None else glance.reshape(1, 3).expand(m * horizon, 3)
        pose = model.observe(windows, g).reshape(m, horizon, 3)
        if with_critic:
            sigma = model.critic_sigma(windows, g).reshape(m, horizon, 3)
        else:
            sigma = torch.zeros((m, horizon, 3), dtype=buffer.dtype)
    return RolloutResult(features=traj[:, length:], pose=pose, sigma=sigma, feature_var=var)


def observe_jacobian(model: RolloutModel, buffer: torch.Tensor,
                     glance: torch.Tensor | None = None, rel_step: float = 1e-3) -> torch.Tensor:
    """(3, 6) finite-difference Jacobian of Γ w.r.t. the newest feature row, at ``buffer``.

    Maps the transition model's feature variance to pose variance (one batched Γ call of 7).
    The step is relative to each feature's magnitude because the columns differ in scale by
    orders of magnitude (normalised angles vs. load units).
    """
    w = model.window
    with torch.inference_mode():
        base = buffer[-w:]
        step = rel_step * torch.clamp(base[-1].abs(), min=1.0)
        batch = base.unsqueeze(0).repeat(7, 1, 1)
        idx = torch.arange(6)
        batch[idx + 1, -1, idx] += step
        g = None if glance is None else glance.reshape(1, 3).expand(7, 3)
        out = model.observe(batch, g)
        return ((out[1:] - out[0]) / step.unsqueeze(1)).T


class FeatureBuffer:
    """The last L feature rows of the running episode, padded at the start by repeating row 0."""

    def __init__(self, length: int):
        self.length = int(length)
        self._rows: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the episode."""
        self._rows = None

    def push(self, features: np.ndarray) -> None:
        """Append one (6,) row."""
        f = np.asarray(features, dtype=np.float64)
        if f.shape != (6,):
            raise ValueError(f"features must have shape (6,), got {f.shape}")
        if self._rows is None:
            self._rows = np.repeat(f[None], self.length, axis=0)
        else:
            self._rows = np.concatenate([self._rows[1:], f[None]], axis=0)

    @property
    def empty(self) -> bool:
        """No row pushed since the last reset."""
        return self._rows is None

    def array(self) -> np.ndarray:
        """(L, 6) oldest first."""
        if self._rows is None:
            raise RuntimeError("FeatureBuffer is empty: push a row first")
        return self._rows.copy()

    def tensor(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(L, 6) as a torch tensor."""
        return torch.as_tensor(self.array(), dtype=dtype)
