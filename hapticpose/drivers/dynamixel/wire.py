"""What the bytes on the wire mean: SDK result codes, byte order, status-packet error bytes.

Pure functions of the protocol, so the emulator-free tests can check them and `DynamixelBus`
only has to send and receive.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hapticpose.drivers.dynamixel.errors import (
    BusConfigError,
    ServoCommandError,
    ServoHardwareError,
)
from hapticpose.drivers.dynamixel.tables import (
    P1_ERROR_BITS,
    P1_HARDWARE_BITS,
    P2_ALERT_BIT,
    P2_ERROR_NUMBERS,
    decode_bits,
)

#: dynamixel_sdk result codes (copied as data so the module imports without the SDK).
COMM_SUCCESS = 0
COMM_RX_TIMEOUT = -3001
COMM_RX_CORRUPT = -3002


def le_bytes(value: int, size: int) -> list[int]:
    """``value`` as ``size`` little-endian bytes (the control table's byte order)."""
    return [(int(value) >> (8 * k)) & 0xFF for k in range(size)]


def from_le(data: Any, signed: bool = False) -> int:
    """The integer little-endian ``data`` holds (two's complement when ``signed``)."""
    value = 0
    for k, b in enumerate(data):
        value |= (int(b) & 0xFF) << (8 * k)
    if signed and data and value & (1 << (8 * len(data) - 1)):
        value -= 1 << (8 * len(data))
    return value


def is_command_error(protocol: float, error: int) -> bool:
    """Whether a status packet's error byte says the instruction was rejected."""
    if protocol == 1.0:
        return bool(error & ~P1_HARDWARE_BITS & 0x7F)
    return bool(error & 0x7F)


def check_stuffing(protocol: float, sid: int, payload: list[int]) -> None:
    """Refuse a Protocol 2.0 instruction the SDK would send without its byte stuffing.

    Raises:
        BusConfigError: ``payload`` contains FF FF FD.
    """
    # dynamixel_sdk 4.1.0's txPacket discards addStuffing's result when stuffing changes the
    # length, so an instruction whose bytes contain FF FF FD would go out unstuffed and be
    # misread by the servo. Refuse it rather than send a wrong packet.
    if protocol == 2.0 and b"\xff\xff\xfd" in bytes(p & 0xFF for p in payload):
        raise BusConfigError(f"servo {sid}: the bytes to write contain FF FF FD, which "
                             f"dynamixel_sdk 4.1.0 does not byte-stuff; refusing to send")


def check_error_byte(protocol: float, port: str, sid: int, error: int, *,
                     hardware_faults: Callable[[], tuple[str, ...]],
                     raise_hardware: bool = True) -> None:
    """Raise what a status packet's error byte reports.

    Args:
        protocol: 1.0 or 2.0.
        port: the serial device, for the message.
        sid: the servo that sent the packet.
        error: the packet's error byte.
        hardware_faults: reads the servo's fault names (2.0 only flags a hardware alert).
        raise_hardware: whether a hardware fault raises (a command error always does).

    Raises:
        ServoCommandError: the instruction was rejected.
        ServoHardwareError: the servo reports a hardware fault.
    """
    if not error:
        return
    if protocol == 1.0:
        hw = error & P1_HARDWARE_BITS
        if hw and raise_hardware:
            faults = decode_bits(hw, P1_ERROR_BITS)
            raise ServoHardwareError(f"servo {sid} on {port} reports {', '.join(faults)}",
                                     servo_id=sid, faults=faults)
        cmd = error & ~P1_HARDWARE_BITS & 0x7F
        if cmd:
            faults = decode_bits(cmd, P1_ERROR_BITS)
            raise ServoCommandError(f"servo {sid} rejected the instruction: {', '.join(faults)}",
                                    servo_id=sid, faults=faults)
        return
    number = error & 0x7F
    if number:
        name = P2_ERROR_NUMBERS.get(number, f"error {number}")
        raise ServoCommandError(f"servo {sid} rejected the instruction: {name}",
                                servo_id=sid, faults=(name,))
    if error & P2_ALERT_BIT and raise_hardware:
        faults = hardware_faults()
        raise ServoHardwareError(f"servo {sid} on {port} reports "
                                 f"{', '.join(faults) or 'a hardware alert'}",
                                 servo_id=sid, faults=faults)
