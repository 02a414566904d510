"""``hapticpose reach`` (placeholder until the controllers land)."""

from hapticpose._cli.stub import add_unbuilt


def register(sub) -> None:  # noqa: ANN001
    """Add the ``reach`` command."""
    add_unbuilt(sub, "reach", "closed-loop goal reaching in the simulator", "control")
