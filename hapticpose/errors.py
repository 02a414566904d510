"""The root of hapticpose's own error types (a leaf module: it imports nothing).

The command line turns any `HapticposeError` into a one-line message and a non-zero exit;
anything else is a bug and keeps its traceback.
"""


class HapticposeError(Exception):
    """Base class of every error hapticpose raises on purpose (bad input, bad config, device)."""


def printable(text: object) -> str:
    r"""``str(text)`` with every non-printable character escaped (``"\n"`` → ``\n``).

    Then a name taken from a user's file (a key, a column) cannot break a one-line message.
    """
    s = str(text)
    if s.isprintable():
        return s
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in s)
