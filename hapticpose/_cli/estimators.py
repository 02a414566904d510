"""``hapticpose estimate / evaluate / smooth`` (placeholders until the estimators land)."""

from hapticpose._cli.stub import add_unbuilt


def register(sub) -> None:  # noqa: ANN001
    """Add the estimation commands."""
    add_unbuilt(sub, "estimate", "estimate poses of episodes", "estimators")
    add_unbuilt(sub, "evaluate", "evaluate estimators against the true pose", "estimators")
    add_unbuilt(sub, "smooth", "smooth one logged episode", "estimators")
