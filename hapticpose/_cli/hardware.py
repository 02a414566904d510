"""``hapticpose hand / record / emulate`` (placeholders until the drivers land)."""

from hapticpose._cli.stub import add_unbuilt


def register(sub) -> None:  # noqa: ANN001
    """Add the hardware commands."""
    add_unbuilt(sub, "hand", "talk to a real hand (hand probe)", "hardware drivers")
    add_unbuilt(sub, "record", "record episodes from a real hand", "hardware drivers")
    add_unbuilt(sub, "emulate", "run a Dynamixel or FlX emulator on a pseudo-terminal",
                "hardware drivers")
