"""Transition models in feature space (delta form) with an uncertainty."""

from hapticpose.estimation.transition.gp import GPTransition
from hapticpose.estimation.transition.lstm import LSTMTransition
from hapticpose.estimation.transition.mlp import MLPTransition, transition_samples

#: Backend name → class (the ``--transition`` choices).
BACKENDS = {"mlp": MLPTransition, "lstm": LSTMTransition, "gp": GPTransition}


def load_transition(directory):  # noqa: ANN001, ANN201
    """Load any saved transition model (the backend is read from its manifest)."""
    from pathlib import Path

    from hapticpose.estimation.learned.components import read_component

    manifest, arrays = read_component(Path(directory), "transition")
    return transition_from_component(manifest, arrays, Path(directory))


def transition_from_component(manifest, arrays, directory):  # noqa: ANN001, ANN201
    """Build a transition model from a component checked by `parse_component`."""
    return BACKENDS[manifest["backend"]].from_component(manifest, arrays, directory)


__all__ = ["BACKENDS", "GPTransition", "LSTMTransition", "MLPTransition", "load_transition",
           "transition_from_component",
           "transition_samples"]
