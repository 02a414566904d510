"""Dynamixel servos over the real ``dynamixel_sdk`` (Protocol 1.0 and 2.0)."""

from hapticpose.drivers.dynamixel.errors import (
    BusConfigError,
    DynamixelError,
    PortError,
    ServoCommandError,
    ServoCommError,
    ServoHardwareError,
    WrongProtocolError,
)
from hapticpose.drivers.dynamixel.tables import (
    MODELS,
    MODELS_BY_NAME,
    LoadKind,
    LoadUnit,
    LoadUnitError,
    ModelTable,
    Register,
    supported_models,
)

__all__ = ["MODELS", "MODELS_BY_NAME", "BusConfigError", "DynamixelError", "LoadKind",
           "LoadUnit", "LoadUnitError", "ModelTable", "PortError", "Register", "ServoCommError",
           "ServoCommandError", "ServoHardwareError", "WrongProtocolError", "supported_models"]
