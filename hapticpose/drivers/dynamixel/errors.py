"""Errors of the Dynamixel bus; each message names the port and the servo."""

from __future__ import annotations

from hapticpose.errors import HapticposeError


class DynamixelError(HapticposeError):
    """Base of every Dynamixel bus error."""


class BusConfigError(DynamixelError, ValueError):
    """A bad bus configuration (protocol, baud rate, IDs, unknown model)."""


class PortError(DynamixelError):
    """The serial port cannot be opened or went away (cable pulled, adapter unplugged)."""


class ServoCommError(DynamixelError):
    """No valid reply from a servo after every retry (timeout or corrupt packets).

    Attributes:
        servo_id: the servo that did not answer.
        kind: ``timeout`` or ``corrupt``.
    """

    def __init__(self, message: str, *, servo_id: int, kind: str):
        self.servo_id = servo_id
        self.kind = kind
        super().__init__(message)


class WrongProtocolError(ServoCommError):
    """A servo answers, but in the other protocol than the one configured."""


class ServoHardwareError(DynamixelError):
    """A servo reports a hardware fault (overload, overheating, input voltage...).

    Attributes:
        servo_id: the servo.
        faults: fault names, e.g. ``("overload",)``.
    """

    def __init__(self, message: str, *, servo_id: int, faults: tuple[str, ...]):
        self.servo_id = servo_id
        self.faults = faults
        super().__init__(message)


class ServoCommandError(DynamixelError):
    """A servo rejected an instruction (range, access, instruction, checksum error)."""

    def __init__(self, message: str, *, servo_id: int, faults: tuple[str, ...]):
        self.servo_id = servo_id
        self.faults = faults
        super().__init__(message)
