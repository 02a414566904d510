"""``hapticpose train`` (placeholder until the learned-models work lands)."""

from hapticpose._cli.stub import add_unbuilt


def register(sub) -> None:  # noqa: ANN001
    """Add the ``train`` command."""
    add_unbuilt(sub, "train", "train observation, critic and transition models", "learned models")
