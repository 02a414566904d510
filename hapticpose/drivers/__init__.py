"""Hand backends behind the `Hand` interface: simulation, hardware, replay; recorder; emulators.

Imports only `hapticpose.data`. Vendor SDKs (mujoco, dynamixel_sdk, serial) are imported inside
the module that wraps each one, so this package imports without them.
"""

from hapticpose.drivers.base import EpisodeEnded, Hand, HapticSample
from hapticpose.drivers.replay import ReplayHand

__all__ = ["EpisodeEnded", "Hand", "HapticSample", "ReplayHand"]
