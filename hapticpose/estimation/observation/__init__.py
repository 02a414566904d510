"""Observation models Γ: a window of haptic features (+ the glance) → the object pose."""

from hapticpose.estimation.observation.base import (
    ModelFileError,
    WindowObservationModel,
    load_observation,
)
from hapticpose.estimation.observation.gp import LocalGPObservationModel
from hapticpose.estimation.observation.lstm import LSTMObservationModel
from hapticpose.estimation.observation.mlp import MLPObservationModel

#: Backend name → class (the ``--observation`` choices).
BACKENDS = {"gp": LocalGPObservationModel, "mlp": MLPObservationModel,
            "lstm": LSTMObservationModel}

__all__ = ["BACKENDS", "LSTMObservationModel", "LocalGPObservationModel", "MLPObservationModel",
           "ModelFileError", "WindowObservationModel", "load_observation"]
