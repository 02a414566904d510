"""Transition models in feature space (delta form) with an uncertainty."""

from hapticpose.estimation.transition.gp import GPTransition
from hapticpose.estimation.transition.lstm import LSTMTransition
from hapticpose.estimation.transition.mlp import MLPTransition, transition_samples

#: Backend name → class (the ``--transition`` choices).
BACKENDS = {"mlp": MLPTransition, "lstm": LSTMTransition, "gp": GPTransition}


def load_transition(directory):  # noqa: ANN001, ANN201
    """Load any saved transition model (the backend is read from its manifest)."""
    import json
    from pathlib import Path

    from hapticpose.estimation.observation.base import COMPONENT_MANIFEST, ModelFileError

    path = Path(directory) / COMPONENT_MANIFEST
    try:
        backend = json.loads(path.read_text()).get("backend")
    except (OSError, ValueError, AttributeError):
        raise ModelFileError(f"{path}: missing or not valid JSON") from None
    if backend not in BACKENDS:
        raise ModelFileError(f"{path}: unknown transition backend {backend!r}")
    return BACKENDS[backend].load(directory)


__all__ = ["BACKENDS", "GPTransition", "LSTMTransition", "MLPTransition", "load_transition",
           "transition_samples"]
