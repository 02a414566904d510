"""Controllers (open loop, haptic servoing, MPC variants), costs and the closed-loop runner.

Imports `hapticpose.estimation` and `hapticpose.drivers`.
"""

from hapticpose.control.base import Controller

__all__ = ["Controller"]
