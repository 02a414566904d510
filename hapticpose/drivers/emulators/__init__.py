"""Byte-exact emulators of the hand's devices on pseudo-terminals, with fault injection."""

from hapticpose.drivers.emulators.dynamixel import (
    DynamixelEmulator,
    DynamixelFaults,
    ServoSpec,
    default_servos,
)
from hapticpose.drivers.emulators.flx import FlxEmulator, FlxFaults

__all__ = ["DynamixelEmulator", "DynamixelFaults", "FlxEmulator", "FlxFaults", "ServoSpec",
           "default_servos"]
