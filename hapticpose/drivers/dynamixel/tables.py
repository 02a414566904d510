"""Dynamixel control tables and error bits as data, keyed by model number and protocol."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class Register(enum.Enum):
    """Registers the hand uses; each model's table maps them to (address, size)."""

    MODEL_NUMBER = "model_number"
    TORQUE_ENABLE = "torque_enable"
    GOAL_POSITION = "goal_position"
    PRESENT_POSITION = "present_position"
    #: The load signal: Present Current on X series (signed), Present Load on 1.0 servos.
    PRESENT_LOAD = "present_load"
    #: Current limit (X series, EEPROM: torque must be off to write it).
    CURRENT_LIMIT = "current_limit"
    #: Hardware Error Status (X series; Protocol 1.0 reports errors in every status packet).
    HARDWARE_ERROR_STATUS = "hardware_error_status"


class LoadEncoding(enum.Enum):
    """How the raw load register turns into a signed value."""

    #: Two's complement int16 (X-series Present Current, mA-ish units).
    SIGNED_16 = "signed16"
    #: 10-bit magnitude plus a direction bit (bit 10 set = clockwise) on 1.0 servos.
    MAGNITUDE_DIRECTION_10 = "magnitude_direction10"


@dataclass(frozen=True)
class ModelTable:
    """One servo model's facts.

    Attributes:
        name: model name (``XM430-W350``).
        model_number: what PING / address 0 reports.
        protocol: 1.0 or 2.0.
        registers: ``{Register: (address, size_bytes)}``.
        eeprom: registers that may only be written with torque off.
        position_max: largest raw position (resolution - 1).
        load_encoding: how `Register.PRESENT_LOAD` is decoded.
        state_block: (address, size) of one contiguous read covering position and load.
    """

    name: str
    model_number: int
    protocol: float
    registers: dict[Register, tuple[int, int]]
    eeprom: frozenset[Register]
    position_max: int
    load_encoding: LoadEncoding
    state_block: tuple[int, int]

    def address(self, reg: Register) -> tuple[int, int]:
        """(address, size) of ``reg``; `KeyError` names the model when it lacks the register."""
        try:
            return self.registers[reg]
        except KeyError:
            raise KeyError(f"{self.name} has no register {reg.value}") from None


_X_SERIES = {
    Register.MODEL_NUMBER: (0, 2),
    Register.CURRENT_LIMIT: (38, 2),
    Register.TORQUE_ENABLE: (64, 1),
    Register.HARDWARE_ERROR_STATUS: (70, 1),
    Register.GOAL_POSITION: (116, 4),
    Register.PRESENT_LOAD: (126, 2),      # Present Current
    Register.PRESENT_POSITION: (132, 4),
}
_MX_RX = {
    Register.MODEL_NUMBER: (0, 2),
    Register.TORQUE_ENABLE: (24, 1),
    Register.GOAL_POSITION: (30, 2),
    Register.PRESENT_POSITION: (36, 2),
    Register.PRESENT_LOAD: (40, 2),
}


def _x(name: str, number: int) -> ModelTable:
    # Present Current 126..127, Present Velocity 128..131, Present Position 132..135: one read.
    return ModelTable(name, number, 2.0, _X_SERIES, frozenset({Register.CURRENT_LIMIT}), 4095,
                      LoadEncoding.SIGNED_16, (126, 10))


def _p1(name: str, number: int, position_max: int) -> ModelTable:
    # Present Position 36..37, Present Speed 38..39, Present Load 40..41: one read.
    return ModelTable(name, number, 1.0, _MX_RX, frozenset(), position_max,
                      LoadEncoding.MAGNITUDE_DIRECTION_10, (36, 6))


#: Every supported model, by model number.
MODELS: dict[int, ModelTable] = {t.model_number: t for t in (
    _x("XM430-W350", 1020), _x("XM430-W210", 1030), _x("XH430-W350", 1010),
    _x("XH430-W210", 1000), _x("XM540-W270", 1120), _x("XM540-W150", 1130),
    _p1("MX-28", 29, 4095), _p1("MX-64", 310, 4095), _p1("MX-106", 320, 4095),
    _p1("RX-28", 28, 1023), _p1("RX-64", 64, 1023), _p1("AX-12A", 12, 1023),
)}

#: Models by name.
MODELS_BY_NAME: dict[str, ModelTable] = {t.name: t for t in MODELS.values()}

#: Protocol 1.0 status-packet error bits → fault name.
P1_ERROR_BITS: dict[int, str] = {
    0x01: "input voltage", 0x02: "angle limit", 0x04: "overheating", 0x08: "range",
    0x10: "checksum", 0x20: "overload", 0x40: "instruction",
}
#: Protocol 1.0 bits that are hardware faults (the rest are command faults).
P1_HARDWARE_BITS = 0x01 | 0x04 | 0x20

#: Protocol 2.0 status-packet error byte: bit 7 is the hardware alert, bits 0..6 a number.
P2_ALERT_BIT = 0x80
P2_ERROR_NUMBERS: dict[int, str] = {
    1: "result fail", 2: "instruction error", 3: "CRC error", 4: "data range error",
    5: "data length error", 6: "data limit error", 7: "access error",
}
#: X-series Hardware Error Status bits → fault name.
P2_HARDWARE_ERROR_BITS: dict[int, str] = {
    0x01: "input voltage", 0x04: "overheating", 0x08: "motor encoder",
    0x10: "electrical shock", 0x20: "overload",
}

#: Baud rates `dynamixel_sdk.PortHandler.setBaudRate` accepts (it refuses any other).
SDK_BAUDRATES: tuple[int, ...] = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000,
                                  576000, 921600, 1000000, 1152000, 2000000, 2500000, 3000000,
                                  3500000, 4000000)


def decode_bits(value: int, table: dict[int, str]) -> tuple[str, ...]:
    """Names of the bits of ``value`` set in ``table`` (unknown bits as ``bit N``)."""
    names = [name for bit, name in table.items() if value & bit]
    known = 0
    for bit in table:
        known |= bit
    for n in range(8):
        if value & ~known & (1 << n):
            names.append(f"bit {n}")
    return tuple(names)


def decode_load(raw: int, encoding: LoadEncoding) -> int:
    """Signed load from the raw register value.

    Args:
        raw: unsigned register value (2 bytes).
        encoding: the model's `LoadEncoding`.

    Returns:
        Signed load; for 1.0 servos counter-clockwise is positive, clockwise negative.
    """
    raw &= 0xFFFF
    if encoding is LoadEncoding.SIGNED_16:
        return raw - 0x10000 if raw & 0x8000 else raw
    magnitude = raw & 0x3FF
    return -magnitude if raw & 0x400 else magnitude


def encode_load(value: int, encoding: LoadEncoding) -> int:
    """Inverse of `decode_load` (used by the emulator)."""
    if encoding is LoadEncoding.SIGNED_16:
        value = max(-32768, min(32767, int(value)))
        return value & 0xFFFF
    magnitude = min(1023, abs(int(value)))
    return magnitude | (0x400 if value < 0 else 0)


#: Angular range of the raw position register, by its resolution (position_max + 1 counts):
#: 4096 counts span a full turn (X series, MX), 1024 counts span 300° (RX, AX).
POSITION_RANGE_RAD: dict[int, float] = {4096: 2.0 * math.pi, 1024: math.radians(300.0)}


def radians_per_normalised_unit(table: ModelTable) -> float:
    """Radians of one normalised position unit (q = raw / position_max, as the data's q).

    ``angle_rad = q × position_max × (range / (position_max + 1))``: q = 1 is the last raw count.
    """
    counts = table.position_max + 1
    return table.position_max * POSITION_RANGE_RAD[counts] / counts
