"""MuJoCo simulation of the two-finger underactuated hand with FlX pads (the `SimHand` backend).

``mujoco`` is imported only by `hapticpose.drivers.sim.sim_hand` (and lazily by the helpers
here), so listing objects or building configs works without touching the simulator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hapticpose.drivers.sim.collect import CollectConfig, collect, iter_episodes, random_actions
from hapticpose.drivers.sim.fsr import FlxSensor, FsrConfig
from hapticpose.drivers.sim.objects import OBJECTS, ObjectSpec, UnknownObjectError, object_spec

if TYPE_CHECKING:
    from hapticpose.drivers.sim.sim_hand import SimConfig, SimHand, SimulationError

__all__ = [
    "OBJECTS", "CollectConfig", "FlxSensor", "FsrConfig", "ObjectSpec", "SimConfig", "SimHand",
    "SimulationError", "UnknownObjectError", "collect", "iter_episodes", "object_spec",
    "random_actions",
]


def __getattr__(name: str) -> Any:
    if name in ("SimConfig", "SimHand", "SimulationError"):
        from hapticpose.drivers.sim import sim_hand

        return getattr(sim_hand, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
