"""Sub-command modules of the ``hapticpose`` command; each exposes ``register(subparsers)``.

Each module only parses arguments into a config dataclass and calls one library function.
"""
