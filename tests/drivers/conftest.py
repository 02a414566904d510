"""Fixtures for the driver tests: emulators on ptys that always clean up, and a hang watchdog."""

from __future__ import annotations

import faulthandler
import sys
import threading

import pytest

from hapticpose.drivers.dynamixel.bus import BusConfig, DynamixelBus
from hapticpose.drivers.emulators import DynamixelEmulator, FlxEmulator, default_servos

#: No driver test may take longer than this (a hang dumps every thread's stack and exits).
TEST_WATCHDOG_S = 60


@pytest.fixture(autouse=True)
def _watchdog():
    faulthandler.dump_traceback_later(TEST_WATCHDOG_S, exit=True, file=sys.stderr)
    threads_before = set(threading.enumerate())
    yield
    faulthandler.cancel_dump_traceback_later()
    leaked = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()
              and t.name in ("DynamixelEmulator", "FlxEmulator", "FlxReader")]
    assert not leaked, f"threads left running: {leaked}"


@pytest.fixture(params=[2.0, 1.0], ids=["P2", "P1"])
def protocol(request):
    return request.param


@pytest.fixture
def dxl(protocol):
    emu = DynamixelEmulator(protocol, default_servos(protocol)).start()
    yield emu
    emu.stop()


def bus_config(emu: DynamixelEmulator, **kw) -> BusConfig:
    # the emulator thread shares the GIL with the SDK's polling read: on a loaded machine a
    # 10 ms timer let one PING go unanswered three times (tests of timeouts set their own)
    base = dict(port=emu.path, protocol=emu.protocol, ids=(1, 2), latency_timer_ms=25.0,
                retries=2)
    base.update(kw)
    return BusConfig(**base)


@pytest.fixture
def bus(dxl):
    b = DynamixelBus(bus_config(dxl)).open()
    yield b
    b.close()


@pytest.fixture
def flx():
    import numpy as np

    emu = FlxEmulator(rate_hz=100.0, rng=np.random.default_rng(1)).start()
    yield emu
    emu.stop()
