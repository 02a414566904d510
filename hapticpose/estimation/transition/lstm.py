"""Transition model in feature space (delta form) as an ensemble of small LSTMs (k = 2).

Same training, uncertainty and persistence as `MLPTransition` (members predict a mean and a
log-variance of the standardised change; ensemble variance = mean member variance + spread of the
member means); only the network differs: `LSTMDeltaEnsemble`, an LSTM over the k row
differences of the history followed by an MLP head that also sees the action.
"""

from __future__ import annotations

import numpy as np
import torch

from hapticpose.estimation.learned.fitting import FitConfig
from hapticpose.estimation.transition.mlp import MLPTransition, TransitionConfig
from hapticpose.estimation.transition.nets import LSTMDeltaEnsemble


class LSTMTransition(MLPTransition):
    """A batched ensemble of LSTMs (`LSTMDeltaEnsemble`) over x_{t-k..t} and a_t."""

    backend = "lstm"

    def __init__(self, history: int = 2, config: TransitionConfig | None = None,
                 fit: FitConfig | None = None):
        if int(history) < 1:
            raise ValueError(f"an LSTM transition needs history k ≥ 1, got {history}")
        super().__init__(history, config or TransitionConfig(hidden=(128,)), fit)

    def _new_net(self, stats: dict[str, np.ndarray],
                 generator: torch.Generator | None = None) -> torch.nn.Module:
        return LSTMDeltaEnsemble(self.config.members, self.history + 1, range(6), stats,
                                 self.config.hidden, 12, self.config.dropout,
                                 self.config.lstm_hidden, generator)
