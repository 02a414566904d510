"""``hapticpose smooth`` (placeholder until the estimators land)."""

from hapticpose._cli.stub import add_unbuilt


def register(sub) -> None:  # noqa: ANN001
    """Add the ``smooth`` command."""
    add_unbuilt(sub, "smooth", "smooth one logged episode", "estimators")
