"""``hapticpose train / estimate / evaluate`` (placeholders until the learned models land)."""

from hapticpose._cli.stub import add_unbuilt


def register(sub) -> None:  # noqa: ANN001
    """Add the model commands."""
    add_unbuilt(sub, "train", "train observation, critic and transition models", "learned models")
    add_unbuilt(sub, "estimate", "estimate poses of episodes", "learned models")
    add_unbuilt(sub, "evaluate", "evaluate estimators against the true pose", "learned models")
