"""Dynamixel control tables and error bits as data, keyed by model number and protocol."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from hapticpose.drivers.dynamixel.errors import BusConfigError


class Register(enum.Enum):
    """Registers the hand uses; each model's table maps them to (address, size)."""

    MODEL_NUMBER = "model_number"
    TORQUE_ENABLE = "torque_enable"
    GOAL_POSITION = "goal_position"
    PRESENT_POSITION = "present_position"
    #: The load signal at 126 (2.0) or 40 (1.0): Present Current or Present Load, by model.
    PRESENT_LOAD = "present_load"
    #: Current limit (X series, EEPROM: torque must be off to write it).
    CURRENT_LIMIT = "current_limit"
    #: Hardware Error Status (X series; Protocol 1.0 reports errors in every status packet).
    HARDWARE_ERROR_STATUS = "hardware_error_status"


class LoadEncoding(enum.Enum):
    """How the raw load register turns into a signed count."""

    #: Two's complement int16 (X-series and MX(2.0) Present Current or Present Load).
    SIGNED_16 = "signed16"
    #: 10-bit magnitude plus a direction bit (bit 10 set = clockwise) on 1.0 servos.
    MAGNITUDE_DIRECTION_10 = "magnitude_direction10"


class LoadKind(enum.Enum):
    """What a model's load register measures (the e-Manual's name for it)."""

    #: Present Current: motor current, ``unit`` mA per count.
    CURRENT = "current"
    #: Present Load: share of the maximum (stall) torque, ``unit`` percent per count.
    LOAD = "load"


class LoadUnit(enum.Enum):
    """Physical units a load or a load threshold can be given in."""

    #: Percent of the model's stall torque at its rated voltage (every model can give it when
    #: its stall current is known or its register is Present Load).
    PERCENT = "percent"
    #: Motor current in mA (models with Present Current; Present Load models when their stall
    #: current is known).
    MILLIAMPERE = "mA"


class LoadUnitError(BusConfigError):
    """A model's load cannot be given in the asked unit (its e-Manual data lacks the figure)."""


@dataclass(frozen=True)
class ModelTable:
    """One servo model's facts, from its ROBOTIS e-Manual page.

    Attributes:
        name: model name (``XM430-W350``; Protocol 2.0 firmware of an MX: ``MX-28(2.0)``).
        model_number: what PING / address 0 reports.
        protocol: 1.0 or 2.0.
        registers: ``{Register: (address, size_bytes)}``.
        eeprom: registers that may only be written with torque off.
        position_max: largest raw position (resolution - 1).
        load_encoding: how `Register.PRESENT_LOAD` is decoded into a signed count.
        state_block: (address, size) of one contiguous read covering position and load.
        load_kind: what the load register measures (`LoadKind`).
        load_unit: size of one load count: mA (`LoadKind.CURRENT`) or percent of the maximum
            torque (`LoadKind.LOAD`).
        stall_current_ma: stall current at ``rated_voltage_v``, mA (``None``: not in the data
            read for this table, so conversions between current and torque share are refused).
        rated_voltage_v: the recommended supply voltage the stall figures are given at, V.
    """

    name: str
    model_number: int
    protocol: float
    registers: dict[Register, tuple[int, int]]
    eeprom: frozenset[Register]
    position_max: int
    load_encoding: LoadEncoding
    state_block: tuple[int, int]
    load_kind: LoadKind
    load_unit: float
    stall_current_ma: float | None = None
    rated_voltage_v: float | None = None

    def address(self, reg: Register) -> tuple[int, int]:
        """(address, size) of ``reg``; `KeyError` names the model when it lacks the register."""
        try:
            return self.registers[reg]
        except KeyError:
            raise KeyError(f"{self.name} has no register {reg.value}") from None

    def load_scale(self, unit: LoadUnit | str) -> float:
        """Physical units per signed load count of this model.

        Args:
            unit: `LoadUnit` (or its value, ``"percent"`` / ``"mA"``).

        Returns:
            Percent of stall torque, or mA, per count.

        Raises:
            LoadUnitError: the conversion needs a stall current this table does not have.
        """
        unit = LoadUnit(unit)
        kind = self.load_kind
        if (unit is LoadUnit.MILLIAMPERE) == (kind is LoadKind.CURRENT):
            return self.load_unit  # the register's own unit
        if self.stall_current_ma is None:
            other = "percent" if unit is LoadUnit.MILLIAMPERE else "mA"
            raise LoadUnitError(
                f"{self.name} reports Present {'Current' if kind is LoadKind.CURRENT else 'Load'}"
                f" and its stall current is not in hapticpose's table, so its load cannot be "
                f"given in {unit.value}; use load_unit = \"{other}\"")
        if unit is LoadUnit.PERCENT:  # current → share of the stall current (torque ∝ current)
            return self.load_unit / self.stall_current_ma * 100.0
        return self.load_unit / 100.0 * self.stall_current_ma

    def load_to(self, counts: float, unit: LoadUnit | str) -> float:
        """Signed load counts → ``unit``."""
        return float(counts) * self.load_scale(unit)

    def load_from(self, value: float, unit: LoadUnit | str) -> float:
        """A load in ``unit`` → signed counts (not rounded)."""
        return float(value) / self.load_scale(unit)

    def describe_load(self) -> str:
        """One line on what the load register reports, e.g. ``Present Current, 2.69 mA``."""
        if self.load_kind is LoadKind.CURRENT:
            return f"Present Current, {self.load_unit:g} mA per count"
        return f"Present Load, {self.load_unit:g} % of max torque per count"


# Addresses shared by every X-series and MX(2.0) model (Protocol 2.0 control table).
_P2_COMMON = {
    Register.MODEL_NUMBER: (0, 2),
    Register.TORQUE_ENABLE: (64, 1),
    Register.HARDWARE_ERROR_STATUS: (70, 1),
    Register.GOAL_POSITION: (116, 4),
    Register.PRESENT_LOAD: (126, 2),      # Present Current or Present Load, by model
    Register.PRESENT_POSITION: (132, 4),
}
#: Models with Present Current also have a Current Limit (EEPROM).
_P2_CURRENT = {**_P2_COMMON, Register.CURRENT_LIMIT: (38, 2)}
_MX_RX = {
    Register.MODEL_NUMBER: (0, 2),
    Register.TORQUE_ENABLE: (24, 1),
    Register.GOAL_POSITION: (30, 2),
    Register.PRESENT_POSITION: (36, 2),
    Register.PRESENT_LOAD: (40, 2),
}


def _p2_current(name: str, number: int, ma_per_count: float, stall_ma: float | None,
                volts: float | None) -> ModelTable:
    # Present Current 126..127, Present Velocity 128..131, Present Position 132..135: one read.
    return ModelTable(name, number, 2.0, _P2_CURRENT, frozenset({Register.CURRENT_LIMIT}), 4095,
                      LoadEncoding.SIGNED_16, (126, 10), LoadKind.CURRENT, ma_per_count,
                      stall_ma, volts)


def _p2_load(name: str, number: int, stall_ma: float | None, volts: float | None) -> ModelTable:
    # Present Load at 126 (0.1 % of max torque, -1000..1000): the same one read.
    return ModelTable(name, number, 2.0, _P2_COMMON, frozenset(), 4095, LoadEncoding.SIGNED_16,
                      (126, 10), LoadKind.LOAD, 0.1, stall_ma, volts)


def _p1(name: str, number: int, position_max: int) -> ModelTable:
    # Present Position 36..37, Present Speed 38..39, Present Load 40..41 (about 0.1 %): one read.
    return ModelTable(name, number, 1.0, _MX_RX, frozenset(), position_max,
                      LoadEncoding.MAGNITUDE_DIRECTION_10, (36, 6), LoadKind.LOAD, 0.1)


# Facts from each model's e-Manual page; stall current at the recommended voltage, ``None``
# where that page's figure was not available. Models sharing every figure (the gear variants
# of one motor, mostly) are one row, so a figure is written once: ({name: model number}, ...).
#: Present Current models: (variants, mA per count, stall mA, at V).
_CURRENT_ROWS: tuple[tuple[dict[str, int], float, float | None, float | None], ...] = (
    ({"XL330-M077": 1190, "XL330-M288": 1200}, 1.0, 1470, 5.0),
    ({"XM430-W210": 1030, "XM430-W350": 1020}, 2.69, 2300, 12.0),
    ({"XH430-W210": 1010, "XH430-W350": 1000}, 2.69, 1300, 12.0),
    ({"XH430-V210": 1050, "XH430-V350": 1040}, 1.34, 700, 24.0),
    ({"XD430-T210": 1011, "XD430-T350": 1001}, 2.69, None, None),
    ({"XM540-W150": 1130, "XM540-W270": 1120}, 2.69, 4400, 12.0),
    ({"XH540-W150": 1110, "XH540-W270": 1100}, 2.69, 4900, 12.0),
    ({"XH540-V150": 1150, "XH540-V270": 1140}, 2.69, 2400, 24.0),
    ({"XW430-T200": 1280, "XW430-T333": 1270}, 2.69, None, None),
    ({"XW540-T140": 1180, "XW540-T260": 1170}, 2.69, 4900, 12.0),
    ({"MX-64(2.0)": 311}, 3.36, 4100, 12.0),
    ({"MX-106(2.0)": 321}, 3.36, 5200, 12.0),
)
#: Present Load models (0.1 % of max torque per count): (variants, stall mA, at V).
_LOAD_ROWS: tuple[tuple[dict[str, int], float | None, float | None], ...] = (
    ({"XL430-W250": 1060, "2XL430-W250": 1090}, 1300, 11.1),
    ({"XC430-W150": 1070, "XC430-W240": 1080, "2XC430-W250": 1160, "MX-28(2.0)": 30},
     1400, 12.0),
)
#: Protocol 1.0 (Present Load, 10-bit magnitude + direction bit, about 0.1 % per count):
#: (variants, largest raw position).
_P1_ROWS: tuple[tuple[dict[str, int], int], ...] = (
    ({"MX-28": 29, "MX-64": 310, "MX-106": 320}, 4095),
    ({"RX-28": 28, "RX-64": 64, "AX-12A": 12}, 1023),
)

#: Every supported model, by model number.
MODELS: dict[int, ModelTable] = {t.model_number: t for t in (
    *(_p2_current(name, number, *facts) for variants, *facts in _CURRENT_ROWS
      for name, number in variants.items()),
    *(_p2_load(name, number, *facts) for variants, *facts in _LOAD_ROWS
      for name, number in variants.items()),
    *(_p1(name, number, *facts) for variants, *facts in _P1_ROWS
      for name, number in variants.items()),
)}

#: Models by name.
MODELS_BY_NAME: dict[str, ModelTable] = {t.name: t for t in MODELS.values()}


def supported_models(protocol: float | None = None) -> str:
    """``XL330-M077 (1190), ...`` for messages: every model (of ``protocol``), by name."""
    tables = sorted((t for t in MODELS.values() if protocol is None or t.protocol == protocol),
                    key=lambda t: t.name)
    return ", ".join(f"{t.name} ({t.model_number})" for t in tables)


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
