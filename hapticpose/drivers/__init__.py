"""Hand backends behind the `Hand` interface: simulation, hardware, replay; recorder; emulators.

Imports only `hapticpose.data`. Vendor SDKs (mujoco, dynamixel_sdk, serial) are imported inside
the module that wraps each one, so this package imports without them: `SimHand` and
`HardwareHand` are resolved on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hapticpose.drivers.base import EpisodeEnded, Hand, HapticSample
from hapticpose.drivers.replay import ReplayHand

if TYPE_CHECKING:
    from hapticpose.drivers.hand_config import HandConfig
    from hapticpose.drivers.hardware_hand import HardwareHand
    from hapticpose.drivers.sim.sim_hand import SimHand

_LAZY = {"HardwareHand": "hapticpose.drivers.hardware_hand",
         "HandConfig": "hapticpose.drivers.hand_config",
         "SimHand": "hapticpose.drivers.sim.sim_hand"}

__all__ = ["EpisodeEnded", "Hand", "HandConfig", "HapticSample", "HardwareHand", "ReplayHand",
           "SimHand"]


def __getattr__(name: str) -> Any:
    """Import the vendor-SDK backends only when asked for (PEP 562)."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'hapticpose.drivers' has no attribute {name!r}")
