"""`DynamixelBus` through the real dynamixel_sdk against the pty emulator, byte for byte."""

from __future__ import annotations

import time

import pytest

from hapticpose.drivers.dynamixel.bus import BusConfig, DynamixelBus
from hapticpose.drivers.dynamixel.errors import (
    BusConfigError,
    PortError,
    ServoCommandError,
    ServoCommError,
    ServoHardwareError,
    WrongProtocolError,
)
from hapticpose.drivers.dynamixel.probe import probe
from hapticpose.drivers.dynamixel.tables import (
    MODELS_BY_NAME,
    LoadEncoding,
    Register,
    decode_load,
    encode_load,
)
from hapticpose.drivers.emulators import DynamixelEmulator, ServoSpec
from hapticpose.drivers.emulators.dynamixel_packets import p1_packet, p2_packet, p2_status

from .conftest import bus_config


def rx(emu):
    return [b for d, b in emu.trace if d == "rx"]


def tx(emu):
    return [b for d, b in emu.trace if d == "tx"]


def test_detects_models(bus, protocol):
    want = "XM430-W350" if protocol == 2.0 else "MX-28"
    assert {i: t.name for i, t in bus.tables.items()} == {1: want, 2: want}


def test_p2_sync_read_bytes(protocol, dxl, bus):
    if protocol != 2.0:
        pytest.skip("Protocol 2.0 only")
    dxl.clear_trace()
    state = bus.read_state()
    assert rx(dxl) == [p2_packet(0xFE, 0x82, bytes([126, 0, 10, 0, 1, 2]))]
    replies = tx(dxl)
    assert len(replies) == 2
    for sid, reply in zip((1, 2), replies, strict=True):
        mem = dxl.servos[sid].memory
        assert reply == p2_status(sid, 0, bytes(mem[126:136]))
    assert state.position.tolist() == [1024, 1024]


def test_p1_reads_each_servo_bytes(protocol, dxl, bus):
    if protocol != 1.0:
        pytest.skip("Protocol 1.0 only")
    dxl.clear_trace()
    bus.read_state()
    assert rx(dxl) == [p1_packet(1, 0x02, bytes([36, 6])), p1_packet(2, 0x02, bytes([36, 6]))]
    assert tx(dxl)[0] == p1_packet(1, 0, bytes(dxl.servos[1].memory[36:42]))


def test_ping_bytes(protocol, dxl):
    DynamixelBus(bus_config(dxl)).open(detect=False).close()
    dxl.clear_trace()
    with DynamixelBus(bus_config(dxl, ids=(1,))) as b:
        assert b.tables[1].model_number == dxl.servos[1].table.model_number
    if protocol == 2.0:
        assert rx(dxl) == [p2_packet(1, 0x01, b"")]
        assert tx(dxl) == [p2_status(1, 0, bytes([0xFC, 0x03, 46]))]  # model 1020, firmware 46
    else:
        # Protocol 1.0 PING has no model number: the SDK reads address 0 right after.
        assert rx(dxl) == [p1_packet(1, 0x01), p1_packet(1, 0x02, bytes([0, 2]))]


def test_goal_write_bytes_and_effect(protocol, dxl, bus):
    bus.set_torque(True)
    bus.read_state()  # a round trip: the emulator has taken the (reply-less) torque write
    dxl.clear_trace()
    bus.write_goal_positions({1: 2000, 2: 1800})
    if protocol == 2.0:
        want = p2_packet(0xFE, 0x83, bytes([116, 0, 4, 0, 1]) + (2000).to_bytes(4, "little")
                         + bytes([2]) + (1800).to_bytes(4, "little"))
        deadline = time.monotonic() + 1.0
        while not rx(dxl) and time.monotonic() < deadline:  # SYNC_WRITE has no reply to wait for
            time.sleep(0.001)
        assert rx(dxl) == [want]
        assert tx(dxl) == []
    else:
        assert rx(dxl) == [p1_packet(1, 0x03, bytes([30, 0xD0, 0x07])),
                           p1_packet(2, 0x03, bytes([30, 0x08, 0x07]))]
    assert dxl.goal_positions() == {1: 2000, 2: 1800}


def test_byte_stuffing_received_and_refused_on_send(protocol, dxl, bus):
    if protocol != 2.0:
        pytest.skip("byte stuffing is Protocol 2.0")
    # The emulator stuffs its reply; the SDK must unstuff it.
    dxl.servos[1].memory[116:120] = b"\xff\xff\xfd\x00"
    dxl.clear_trace()
    assert bus._read_bytes(1, 116, 4) == [0xFF, 0xFF, 0xFD, 0x00]
    assert b"\xff\xff\xfd\xfd" in tx(dxl)[0][7:]
    # dynamixel_sdk 4.1.0 drops its own TX stuffing: the bus refuses rather than send it wrong.
    dxl.clear_trace()
    with pytest.raises(BusConfigError, match="FF FF FD"):
        bus._write_bytes(1, 116, [0xFF, 0xFF, 0xFD, 0x00])
    assert rx(dxl) == []


def test_load_encodings():
    assert decode_load(0xFFF6, LoadEncoding.SIGNED_16) == -10
    assert decode_load(0x400 | 300, LoadEncoding.MAGNITUDE_DIRECTION_10) == -300
    assert decode_load(300, LoadEncoding.MAGNITUDE_DIRECTION_10) == 300
    for enc in LoadEncoding:
        for v in (-1023, -1, 0, 1, 512, 1023):
            assert decode_load(encode_load(v, enc), enc) == v


def test_signed_loads_through_the_bus(protocol, dxl, bus):
    s2 = dxl.servos[2]
    reg = Register.PRESENT_LOAD
    addr, size = s2.table.address(reg)
    s2.spec.contact_position = None
    bus.set_torque(True)
    # Finger 2's sign convention is negative: press it past contact.
    s2.spec.contact_position = 900
    state = bus.read_state()
    assert state.load[1] < 0, state
    assert state.load[0] == 0
    raw = int.from_bytes(s2.memory[addr:addr + size], "little")
    assert decode_load(raw, s2.table.load_encoding) == state.load[1]


def test_dropped_reply_is_retried_and_counted(protocol, dxl, bus):
    dxl.faults.drop_replies = 1
    state = bus.read_state()
    assert state.position.shape == (2,)
    assert bus.stats.retries >= 1 and bus.stats.timeouts >= 1


def test_corrupt_reply_is_retried_and_counted(protocol, dxl, bus):
    dxl.faults.corrupt_replies = 1
    bus.read_state()
    assert bus.stats.retries >= 1 and bus.stats.corrupt >= 1


def test_persistent_corruption_is_a_clear_error(protocol, dxl, bus):
    dxl.faults.corrupt_replies = 100
    with pytest.raises(ServoCommError, match="corrupt replies") as exc:
        bus.read_state()
    assert exc.value.kind == "corrupt"


def test_missing_servo_times_out_within_the_configured_bound(protocol, dxl):
    cfg = bus_config(dxl, ids=(1, 7), retries=1, latency_timer_ms=2.0)
    t0 = time.monotonic()
    with pytest.raises(ServoCommError, match="servo 7.*no reply to PING after 2 attempts"):
        DynamixelBus(cfg).open()
    # 2 attempts × (2 × 2 ms + 2 ms) + one probe of the other protocol: well under 0.5 s.
    assert time.monotonic() - t0 < 0.5


def test_silent_servo_during_reads(protocol, dxl, bus):
    dxl.faults.silent_ids = {2}
    with pytest.raises(ServoCommError, match="servo 2") as exc:
        bus.read_state()
    assert exc.value.kind == "timeout"


def test_wrong_protocol_is_named(protocol, dxl):
    other = 1.0 if protocol == 2.0 else 2.0
    with pytest.raises(WrongProtocolError, match=f"answers Protocol {protocol}"):
        # a generous timeout: an emulator starved by a loaded machine must not pass for silence
        DynamixelBus(bus_config(dxl, protocol=other, latency_timer_ms=40.0)).open()


def test_wrong_protocol_probe_is_counted_by_the_one_retry_helper(protocol, dxl):
    b = DynamixelBus(bus_config(dxl, protocol=1.0 if protocol == 2.0 else 2.0,
                                latency_timer_ms=40.0))
    with pytest.raises(WrongProtocolError):
        b.open()
    n = b.config.retries + 1
    # every PING in the configured protocol timed out; the other protocol's first PING answered
    assert (b.stats.transactions, b.stats.timeouts, b.stats.retries) == (n + 1, n, n - 1)


def test_hardware_error_bit_names_servo_and_fault(protocol, dxl, bus):
    dxl.set_hardware_error(2, 0x20)  # overload
    with pytest.raises(ServoHardwareError, match="servo 2.*overload") as exc:
        bus.read_state()
    assert exc.value.servo_id == 2 and exc.value.faults == ("overload",)
    dxl.set_hardware_error(2, 0x04 | 0x01)
    with pytest.raises(ServoHardwareError, match="input voltage, overheating"):
        bus.read_state()


def test_disconnect_is_a_port_error(protocol, dxl, bus):
    bus.read_state()
    dxl.disconnect()
    with pytest.raises(PortError, match="link lost"):
        for _ in range(3):
            bus.read_state()


def test_missing_port():
    with pytest.raises(PortError, match="cannot open /nonexistent/ttyUSB9"):
        DynamixelBus(BusConfig(port="/nonexistent/ttyUSB9")).open()


@pytest.mark.parametrize("kw, msg", [
    ({"protocol": 3}, "protocol must be 1 or 2"),
    ({"baudrate": 1234}, "baud rate 1234"),
    ({"ids": (1, 1)}, "distinct"),
    ({"retries": -1}, "retries"),
    ({"models": {1: "XX-99"}}, "unknown model"),
])
def test_bad_configs(kw, msg):
    with pytest.raises(BusConfigError, match=msg):
        DynamixelBus(BusConfig(port="/dev/null", **kw))


def test_current_limit_is_eeprom_torque_off_only(protocol, dxl, bus):
    if protocol != 2.0:
        pytest.skip("current limit is an X-series register")
    bus.set_torque(True)
    with pytest.raises(ServoCommandError, match="EEPROM"):
        bus.write(Register.CURRENT_LIMIT, {1: 500})
    bus.set_torque(False)
    bus.write(Register.CURRENT_LIMIT, {1: 500, 2: 600})
    assert bus.read(Register.CURRENT_LIMIT) == {1: 500, 2: 600}


def test_goal_outside_range_is_refused(protocol, bus):
    with pytest.raises(BusConfigError, match="goal position 99999"):
        bus.write_goal_positions({1: 99999})


def test_out_of_table_read_is_a_command_error(protocol, dxl, bus):
    with pytest.raises(ServoCommandError, match="servo 1 rejected"):
        bus._read_bytes(1, 250, 4)


def test_probe_result(protocol, dxl):
    r = probe(bus_config(dxl))
    n = dxl.servos[1].table.model_number
    assert [s["id"] for s in r["servos"]] == [1, 2]
    assert all(s["model_number"] == n and s["position"] == 1024 and s["load"] == 0
               for s in r["servos"])
    assert r["ms_per_cycle"] > 0


def test_mixed_models_on_p2_fall_back_to_individual_reads():
    emu = DynamixelEmulator(2.0, [ServoSpec(1, "XM430-W350"), ServoSpec(2, "XM540-W270")])
    with emu:
        with DynamixelBus(BusConfig(port=emu.path, latency_timer_ms=2.0)) as b:
            assert b.tables[2] is MODELS_BY_NAME["XM540-W270"]
            assert b.read_state().position.tolist() == [1024, 1024]


def test_flooding_port_cannot_hang_the_sdk(protocol):
    """A device that streams header-like bytes forever: the SDK's loop must still end."""
    import os
    import threading
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()
    # An invalid ID (0xFF) after a valid-looking header: the SDK drops one byte and loops.
    junk = (b"\xff\xff\xfd\x00\xff" if protocol == 2.0 else b"\xff\xff\xff\xff") * 64

    os.set_blocking(master, False)

    def flood():
        while not stop.is_set():
            try:
                os.write(master, junk)
            except BlockingIOError:
                time.sleep(0.0002)
            except OSError:
                break

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    try:
        cfg = BusConfig(port=os.ttyname(slave), protocol=protocol, ids=(1,),
                        latency_timer_ms=2.0, retries=1)
        t0 = time.monotonic()
        with pytest.raises(ServoCommError):
            DynamixelBus(cfg).open()
        assert time.monotonic() - t0 < 2.0
    finally:
        stop.set()
        t.join(2)
        os.close(master)
        os.close(slave)


def test_p1_sync_write_and_p2_broadcast_ping_in_the_emulator(protocol, dxl, bus):
    import dynamixel_sdk as sdk

    if protocol == 2.0:
        ph = sdk.PacketHandler(2.0)
        found, result = ph.broadcastPing(bus._port)
        assert result == 0 and sorted(found) == [1, 2]
        return
    bus.set_torque(True)
    gw = sdk.GroupSyncWrite(bus._port, sdk.PacketHandler(1.0), 30, 2)
    gw.addParam(1, [0x10, 0x02])
    gw.addParam(2, [0x20, 0x03])
    bus._port.is_using = False
    assert gw.txPacket() == 0
    deadline = time.monotonic() + 1.0
    while dxl.goal_positions() != {1: 0x210, 2: 0x320} and time.monotonic() < deadline:
        time.sleep(0.002)
    assert dxl.goal_positions() == {1: 0x210, 2: 0x320}
    assert rx(dxl)[-1] == p1_packet(0xFE, 0x83, bytes([30, 2, 1, 0x10, 0x02, 2, 0x20, 0x03]))


def test_reboot_clears_a_hardware_error(protocol, dxl, bus):
    dxl.set_hardware_error(1, 0x20)
    with pytest.raises(ServoHardwareError):
        bus.read_state()
    if protocol == 1.0:
        with pytest.raises(BusConfigError, match="REBOOT needs Protocol 2.0"):
            bus.reboot(1)
        return
    bus.reboot(1)
    assert bus.read_state().position.shape == (2,)
    assert dxl.torque()[1] == 0  # comes back with torque off, like the real servo


def test_late_reply_is_discarded_not_taken_for_the_next_answer(protocol, dxl):
    """A reply arriving after the timeout must not answer the retry or the next read."""
    cfg = bus_config(dxl, latency_timer_ms=2.0, retries=2, retry_flush_ms=100.0)
    with DynamixelBus(cfg) as b:
        b.set_torque(False)
        mem = dxl.servos[1].memory
        addr = dxl.servos[1].table.address(Register.GOAL_POSITION)[0]
        size = dxl.servos[1].table.address(Register.GOAL_POSITION)[1]
        mem[addr:addr + size] = (111).to_bytes(size, "little")
        dxl.faults.late_replies, dxl.faults.late_by_s = 1, 0.06  # far past the ~6 ms timeout
        # Change the register while the late reply (saying 111) is in flight.
        import threading
        threading.Timer(0.03, lambda: mem.__setitem__(slice(addr, addr + size),
                                                      (222).to_bytes(size, "little"))).start()
        got = b._read_bytes(1, addr, size)
        assert int.from_bytes(bytes(got), "little") == 222
        assert b.stats.retries == 1 and dxl.stats["late"] == 1
        # ...and nothing stale is left for the next transaction.
        assert int.from_bytes(bytes(b._read_bytes(1, addr, size)), "little") == 222
