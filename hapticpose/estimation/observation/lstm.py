"""Γ as an LSTM over the last w rows, then a ReLU head (the paper's LSTM, smaller: see below).

The paper used 2 × 256 LSTM layers; on 2 shared CPU cores that misses the 5-minute training
budget, so the default is one 64-unit layer + a 128-unit head (measured in benchmarks/models.py).
"""

from __future__ import annotations

from hapticpose.estimation.learned.fitting import FitConfig
from hapticpose.estimation.observation.nets import NetConfig
from hapticpose.estimation.observation.neural import NeuralObservationModel


class LSTMObservationModel(NeuralObservationModel):
    """LSTM backend: 3 averaged members of 1 × 64 LSTM + 128-unit ReLU head, early stopping."""

    backend = "lstm"
    default_net = NetConfig(kind="lstm", hidden=(128,), lstm_hidden=64, lstm_layers=1,
                            dropout=0.1)
    default_fit = FitConfig(epochs=40, batch_size=256, lr=3e-3, weight_decay=1e-5, patience=6)
    #: Three members averaged: early stopping on a small validation role makes one network noisy.
    default_members = 3
