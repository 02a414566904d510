"""Names of the controllers ``hapticpose reach`` offers (import-free, for the command line)."""

#: The ``--controller`` choices, in Table III order.
CONTROLLERS = ("ol", "hs", "mpc", "mpc-critic", "mpc-cov", "vs", "mpc-vis")
