"""The pure meaning of the bytes on the wire, checked without a port."""

from __future__ import annotations

import pytest

from hapticpose.drivers.dynamixel.errors import (
    BusConfigError,
    ServoCommandError,
    ServoHardwareError,
)
from hapticpose.drivers.dynamixel.wire import (
    check_error_byte,
    check_stuffing,
    from_le,
    is_command_error,
    le_bytes,
)


@pytest.mark.parametrize("value, size", [(0, 1), (255, 1), (2047, 2), (123456, 4), (2**32 - 1, 4)])
def test_little_endian_round_trip(value, size):
    assert from_le(le_bytes(value, size)) == value


def test_signed_read_is_twos_complement():
    assert from_le(le_bytes(2**32 - 5, 4), signed=True) == -5
    assert from_le([0xFF, 0x7F], signed=True) == 32767


def _no_read():
    raise AssertionError("the fault register must not be read")


def test_protocol1_error_bits_split_into_hardware_and_command_faults():
    with pytest.raises(ServoHardwareError, match="overload"):
        check_error_byte(1.0, "/dev/x", 3, 0x20, hardware_faults=_no_read)
    # a hardware fault that is not raised leaves the command fault to raise
    with pytest.raises(ServoCommandError, match="range"):
        check_error_byte(1.0, "/dev/x", 3, 0x20 | 0x08, hardware_faults=_no_read,
                         raise_hardware=False)
    check_error_byte(1.0, "/dev/x", 3, 0x20, hardware_faults=_no_read, raise_hardware=False)
    assert is_command_error(1.0, 0x08) and not is_command_error(1.0, 0x20)


def test_protocol2_alert_reads_the_fault_register_only_when_it_raises():
    with pytest.raises(ServoHardwareError, match="servo 2 on /dev/x reports overheating"):
        check_error_byte(2.0, "/dev/x", 2, 0x80, hardware_faults=lambda: ("overheating",))
    check_error_byte(2.0, "/dev/x", 2, 0x80, hardware_faults=_no_read, raise_hardware=False)
    with pytest.raises(ServoCommandError, match="data range error"):
        check_error_byte(2.0, "/dev/x", 2, 0x84, hardware_faults=_no_read)
    assert is_command_error(2.0, 0x04) and not is_command_error(2.0, 0x80)


def test_unstuffable_payload_is_refused_on_protocol2_only():
    with pytest.raises(BusConfigError, match="FF FF FD"):
        check_stuffing(2.0, 1, [116, 0, 0xFF, 0xFF, 0xFD, 0])
    check_stuffing(1.0, 1, [116, 0, 0xFF, 0xFF, 0xFD, 0])
