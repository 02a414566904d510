"""The root of hapticpose's own error types (a leaf module: it imports nothing).

The command line turns any `HapticposeError` into a one-line message and a non-zero exit;
anything else is a bug and keeps its traceback.
"""


class HapticposeError(Exception):
    """Base class of every error hapticpose raises on purpose (bad input, bad config, device)."""
