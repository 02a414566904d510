"""`ModelSetRolloutModel`: the `RolloutModel` of a trained model set (its torch functions)."""

from __future__ import annotations

import numpy as np
import torch

from hapticpose.control.prefix_gamma import PrefixSharedLSTMGamma
from hapticpose.control.rollout import RolloutModel
from hapticpose.estimation.contracts import ControlModels
from hapticpose.estimation.inference.cpu import native_bf16
from hapticpose.estimation.inference.dense_forms import DenseDeltaEnsemble, FoldedWindowMLP

__all__ = ["ModelSetRolloutModel", "native_bf16"]


class ModelSetRolloutModel(RolloutModel):
    """`RolloutModel` over a trained `hapticpose.estimation.models.ModelSet` (its torch functions).

    With ``bf16=True`` the networks run under bfloat16 autocast (native bf16 matmuls where the
    CPU has them), while the state stays float32: the rollout accumulates
    feature deltas in float32, and Γ's output is decoded to millimetres in float32 (a bfloat16
    pose would be quantised to 1 mm at y ≈ 130 mm). `tests/control` checks bf16 against float32.

    Args:
        models: a loaded ModelSet (any `ControlModels`).
        bf16: run the networks in bfloat16 autocast; ``None``: where the CPU has native bf16
            matmuls (`native_bf16`), else float32.
        fast_layers: evaluate an MLP transition ensemble as `DenseDeltaEnsemble`, an MLP
            critic as `FoldedWindowMLP` and an LSTM Γ on a rollout's windows as
            `PrefixSharedLSTMGamma` when their structure allows (False: always the models' own
            torch code, e.g. to benchmark a controller on the models as they ship).
        prefix_gamma: use `PrefixSharedLSTMGamma` (with ``fast_layers``); False re-runs Γ on
            every unfolded window (the same function, slower; for benchmarks and tests).
    """

    def __init__(self, models: ControlModels, bf16: bool | None = False,
                 fast_layers: bool = True, prefix_gamma: bool = True):
        self.models = models
        self.window = int(models.window)
        self.history = int(models.history)
        self.uses_glance = bool(models.feature_set.glance)
        self.bf16 = native_bf16() if bf16 is None else bool(bf16)
        dtype = torch.bfloat16 if self.bf16 else torch.float32
        self.fused = DenseDeltaEnsemble.try_build(
            models.transition, dtype) if fast_layers else None
        self.fused_critic = FoldedWindowMLP.try_build_critic(
            models.critic, dtype) if fast_layers else None
        obs = models.observation
        # Neural Γ (net + pose coder) can be decoded in float32 after a bf16 network pass.
        self._net_observe = hasattr(obs, "net") and hasattr(obs, "coder")
        self.prefix_gamma = PrefixSharedLSTMGamma.try_build(
            obs, self.bf16) if fast_layers and prefix_gamma else None
        self.needs_start = bool(obs.needs_start)
        self._start: torch.Tensor | None = None
        self.stream = getattr(models, "stream_observation", None)
        self._stream_state = None

    def begin_episode(self, first_row: np.ndarray) -> None:
        """See `RolloutModel.begin_episode` (kept when Γ is start-relative)."""
        row = np.asarray(first_row, dtype=np.float32)
        if row.shape != (6,):
            raise ValueError(f"first_row must have shape (6,), got {row.shape}")
        self._start = torch.as_tensor(row)
        self._stream_state = None

    def row_gate(self):  # noqa: ANN201 - an OnlineGate
        """See `RolloutModel.row_gate` (the model set's envelope and columns)."""
        from hapticpose.estimation.envelope import envelope_of
        from hapticpose.estimation.gating import OnlineGate, gate_config_for

        return OnlineGate(envelope_of(self.models), gate_config_for(self.models))

    def advance_stream(self, row: np.ndarray, glance: np.ndarray | None = None) -> None:
        """See `RolloutModel.advance_stream` (the first row after `begin_episode` starts it)."""
        if self.stream is None:
            super().advance_stream(row, glance)
        row = np.asarray(row, dtype=np.float64)
        if self._stream_state is None:
            self._stream_state = self.stream.begin(row, glance if self.uses_glance else None)
        self.stream.advance(self._stream_state, row[None])

    def _stream_started(self):  # noqa: ANN202
        if self._stream_state is None or self._stream_state.pose is None:
            from hapticpose.estimation.observation.windows import ModelInputError

            raise ModelInputError("the stream Γ has read no row of this reach yet "
                                  "(advance_stream first)")
        return self._stream_state

    def stream_pose(self) -> np.ndarray:
        """See `RolloutModel.stream_pose`."""
        return self._stream_started().pose.copy()

    def observe_stream(self, predicted: torch.Tensor, glance: torch.Tensor | None = None
                       ) -> torch.Tensor:
        """See `RolloutModel.observe_stream` (float32; ``glance`` is the state's own)."""
        return self.stream.rollout(self._stream_started(), predicted)

    def _start_rows(self, n: int) -> dict[str, torch.Tensor]:
        """``{"start": (n, 6)}`` for a start-relative Γ, else ``{}``."""
        if not self.needs_start:
            return {}
        if self._start is None:
            from hapticpose.estimation.observation.windows import ModelInputError

            raise ModelInputError("this Γ takes the actuator angles relative to the episode's "
                                  "first row: call begin_episode(first_row) before observing")
        return {"start": self._start.expand(n, 6)}

    def _autocast(self):  # noqa: ANN202
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16)

    def transition(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """See `RolloutModel.transition`."""
        if self.fused is not None:
            return self.fused(history, action, with_var=False)[0]
        with self._autocast():
            return self.models.torch_transition(history, action).float()

    def transition_var(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """See `RolloutModel.transition_var`."""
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
            g = glance if self.uses_glance else None
            return self.models.torch_observe(window, g, **self._start_rows(len(window))).float()

    def observe_rollout(self, traj: torch.Tensor, length: int, horizon: int,
                        glance: torch.Tensor | None = None) -> torch.Tensor:
        """See `RolloutModel.observe_rollout` (`PrefixSharedLSTMGamma` for an LSTM Γ)."""
        if self.prefix_gamma is None or length < self.window - 1:
            return super().observe_rollout(traj, length, horizon, glance)
        start = self._start_rows(1).get("start")
        return self.prefix_gamma(traj, length, horizon, glance if self.uses_glance else None,
                                 None if start is None else start[0])

    def observe_float32(self, window: torch.Tensor, glance: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """See `RolloutModel.observe_float32` (no autocast)."""
        with torch.no_grad():
            g = glance if self.uses_glance else None
            return self.models.torch_observe(window, g, **self._start_rows(len(window))).float()

    def _observe_bf16(self, window: torch.Tensor, glance: torch.Tensor | None) -> torch.Tensor:
        """Γ's network in bf16, its decoding in float32 (`NeuralObservationModel.torch_predict`)."""
        return self.models.observation.torch_predict(
            window.float(), None if glance is None else glance.float(), bf16=True,
            **self._start_rows(len(window)))

    def critic_sigma(self, window: torch.Tensor, glance: torch.Tensor | None = None
                     ) -> torch.Tensor:
        """See `RolloutModel.critic_sigma`."""
        if self.fused_critic is not None and not self.uses_glance:
            return self.fused_critic.sigma(window)
        if self.fused_critic is not None and glance is not None and len(glance) and \
                (glance.stride(0) == 0 or bool((glance == glance[:1]).all())):
            # a rollout's windows share the reach's glance (an expanded row)
            return self.fused_critic.sigma(window, glance[0])
        with self._autocast():
            if self.uses_glance:
                return self.models.torch_critic_sigma(window, glance).float()
            return self.models.torch_critic_sigma(window).float()

