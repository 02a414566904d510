"""``hapticpose sim`` (placeholder until the simulator lands)."""

from hapticpose._cli.stub import add_unbuilt


def register(sub) -> None:  # noqa: ANN001
    """Add the ``sim`` command group."""
    add_unbuilt(sub, "sim", "MuJoCo simulation of the hand (sim collect)", "simulation")
