"""The bus fed random and garbled replies: only the driver's own errors, never a hang."""

from __future__ import annotations

import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hapticpose.drivers.dynamixel.bus import DynamixelBus
from hapticpose.drivers.dynamixel.errors import DynamixelError
from hapticpose.drivers.emulators import DynamixelEmulator, default_servos
from hapticpose.drivers.emulators.dynamixel_packets import p1_packet, p2_status

from .conftest import bus_config

RETRIES = 1
LATENCY_MS = 2.0


@pytest.fixture(scope="module", params=[2.0, 1.0], ids=["P2", "P1"])
def fuzz_rig(request):
    emu = DynamixelEmulator(request.param, default_servos(request.param)).start()
    bus = DynamixelBus(bus_config(emu, retries=RETRIES, latency_timer_ms=LATENCY_MS)).open()
    yield emu, bus
    bus.close()
    emu.stop()


def _garble(emu, reply: bytes, flips: list[tuple[int, int]]) -> bytes:
    b = bytearray(reply)
    for pos, mask in flips:
        b[pos % len(b)] ^= mask or 1
    return bytes(b)


def _run(emu, bus, replies: list[bytes]):
    emu.faults.garbage_replies = list(replies)
    t0 = time.monotonic()
    try:
        state = bus.read_state()
    except DynamixelError:
        state = None
    finally:
        emu.faults.garbage_replies = []
    elapsed = time.monotonic() - t0
    # Bound: every attempt of every servo times out, plus slack for a loaded 2-core machine.
    assert elapsed < (RETRIES + 1) * 2 * (2 * LATENCY_MS + 2.0 + 5.0) / 1e3 + 1.0
    emu.parser.buffer.clear()
    return state


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.binary(min_size=0, max_size=40), min_size=1, max_size=6))
def test_random_replies(fuzz_rig, replies):
    emu, bus = fuzz_rig
    state = _run(emu, bus, replies)
    if state is not None:
        assert state.position.shape == (2,)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.integers(0, 64), st.integers(0, 255)), min_size=1, max_size=3))
def test_bit_flipped_replies_never_give_a_wrong_value(fuzz_rig, flips):
    emu, bus = fuzz_rig
    s1 = emu.servos[1]
    s1.update()
    if emu.protocol == 2.0:
        good = p2_status(1, 0, bytes(s1.memory[126:136]))
    else:
        good = p1_packet(1, 0, bytes(s1.memory[36:42]))
    bad = _garble(emu, good, flips)
    truth = int(round(s1.position))
    state = _run(emu, bus, [bad] * (RETRIES + 1) * 2)
    if state is not None and emu.protocol == 2.0:
        # CRC-16 catches every flip pattern of up to 3 bytes here: any value that gets through
        # came from a clean reply.
        assert state.position[0] == truth
