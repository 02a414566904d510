"""Transition model in feature space (delta form) as an ensemble of small LSTMs (k = 2).

Same training, uncertainty and persistence as `MLPTransition` (members predict a mean and a
log-variance of the standardised change; ensemble variance = mean member variance + spread of the
member means); only the member network differs: `LSTMDeltaNet`, an LSTM over the k row
differences of the history followed by an MLP head that also sees the action.
"""

from __future__ import annotations

import numpy as np
import torch

from hapticpose.estimation.learned.fitting import FitConfig
from hapticpose.estimation.transition.mlp import MLPTransition, TransitionConfig
from hapticpose.estimation.transition.nets import LSTMDeltaNet


class LSTMTransition(MLPTransition):
    """Ensemble of `LSTMDeltaNet` members over x_{t-k..t} and a_t."""

    backend = "lstm"

    def __init__(self, history: int = 2, config: TransitionConfig | None = None,
                 fit: FitConfig | None = None):
        if int(history) < 1:
            raise ValueError(f"an LSTM transition needs history k ≥ 1, got {history}")
        super().__init__(history, config or TransitionConfig(hidden=(128,)), fit)

    def _new_net(self, stats: dict[str, np.ndarray]) -> torch.nn.Module:
        return LSTMDeltaNet(self.history + 1, range(6), stats, self.config.hidden, 12,
                            self.config.dropout, self.config.lstm_hidden)

    @staticmethod
    def _stats_from_state(state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        return LSTMDeltaNet.stats_from_state(state)
