"""The ``dynamixel_sdk`` port handler with the timeouts `BusConfig` gives, not the SDK's globals.

Only `DynamixelBus` opens one; the SDK class is passed in, so this module imports without it.
"""

from __future__ import annotations

import select
from typing import Any

from hapticpose.drivers.dynamixel.config import BusConfig

#: Extra time past the reply timeout after which a port that keeps streaming is cut off, ms.
REPLY_OVERRUN_MS = 20.0


class ReplyOverrun(Exception):  # noqa: N818 - internal signal, never escapes the bus
    """Raised inside the SDK's receive loop to end it; `DynamixelBus` counts it as corrupt."""


def make_port_handler(sdk: Any, cfg: BusConfig) -> Any:
    """A `dynamixel_sdk.PortHandler` whose packet timeout comes from ``cfg``, not module globals."""

    class ConfiguredPortHandler(sdk.PortHandler):
        def setPacketTimeout(self, packet_length):  # noqa: N802, ANN001, ANN202 - SDK API name
            self.packet_start_time = self.getCurrentTime()
            if cfg.timeout_ms is not None:
                self.packet_timeout = self.tx_time_per_byte * packet_length + cfg.timeout_ms
            else:
                self.packet_timeout = (self.tx_time_per_byte * packet_length
                                       + 2.0 * cfg.latency_timer_ms + 2.0)

        def readPort(self, length):  # noqa: N802, ANN001, ANN202 - SDK API name
            # The SDK checks its timeout only while bytes are missing: a port that keeps
            # streaming bytes that never form a valid packet would keep it looping forever.
            if self.packet_timeout > 0 and \
                    self.getTimeSinceStart() > self.packet_timeout + REPLY_OVERRUN_MS:
                raise ReplyOverrun(f"{cfg.port}: bytes keep arriving without a valid reply")
            # The SDK polls a non-blocking port in a tight loop until its timeout; waiting in
            # select() for the first byte (≤ 1 ms at a time) gives the CPU back meanwhile.
            data = self.ser.read(length)
            if not data and self.packet_timeout > 0:
                remaining_ms = self.packet_timeout - self.getTimeSinceStart()
                if remaining_ms > 0:
                    select.select([self.ser.fileno()], [], [], min(remaining_ms, 1.0) / 1e3)
                    data = self.ser.read(length)
            return data

    port = ConfiguredPortHandler(cfg.port)
    port.baudrate = cfg.baudrate
    return port
