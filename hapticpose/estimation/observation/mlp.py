"""Γ as a fully connected network over the flattened window (the paper's FC-NN, with a window)."""

from __future__ import annotations

from hapticpose.estimation.learned.fitting import FitConfig
from hapticpose.estimation.observation.nets import NetConfig
from hapticpose.estimation.observation.neural import NeuralObservationModel


class MLPObservationModel(NeuralObservationModel):
    """MLP backend: 3 averaged members of 2 × 256 ReLU, dropout 0.1, early stopping."""

    backend = "mlp"
    default_net = NetConfig(kind="mlp", hidden=(256, 256), dropout=0.1)
    default_fit = FitConfig(epochs=40, batch_size=256, lr=2e-3, weight_decay=1e-5, patience=6)
    default_members = 3
