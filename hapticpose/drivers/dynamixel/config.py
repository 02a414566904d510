"""`BusConfig`: how to reach the servos of one hand, validated before the port is opened."""

from __future__ import annotations

from dataclasses import dataclass

from hapticpose.drivers.dynamixel.errors import BusConfigError
from hapticpose.drivers.dynamixel.tables import MODELS_BY_NAME, SDK_BAUDRATES


@dataclass
class BusConfig:
    """How to reach the servos.

    Attributes:
        port: serial device (``/dev/ttyUSB0``, or an emulator's pty).
        protocol: 1.0 or 2.0 (anything else is refused: the SDK silently maps it to 2.0).
        baudrate: one of `SDK_BAUDRATES`.
        ids: servo IDs, finger 1 first.
        models: model name per ID (``{1: "XM430-W350"}``); ``None`` detects by PING.
        control_table: the table (a model name) to use for a servo whose reported model number
            hapticpose does not know, e.g. a newer model sharing ``XM430-W350``'s control table
            (``None``: an unknown model is an error that lists the supported ones).
        latency_timer_ms: the USB adapter's latency timer (FTDI default 16 ms; set it to 1 ms on
            real hardware, emulators answer at once).
        timeout_ms: per-packet reply timeout; ``None`` uses the SDK formula
            (bytes × byte time + 2 × latency + 2 ms).
        retries: extra attempts after a timeout or corrupt reply (each one is counted).
        retry_flush_ms: before a retry, wait this long and discard any late reply.
    """

    port: str
    protocol: float = 2.0
    baudrate: int = 1_000_000
    ids: tuple[int, ...] = (1, 2)
    models: dict[int, str] | None = None
    control_table: str | None = None
    latency_timer_ms: float = 16.0
    timeout_ms: float | None = None
    retries: int = 2
    retry_flush_ms: float = 2.0

    def validate(self) -> None:
        """Raise `BusConfigError` on a bad field."""
        if self.protocol not in (1.0, 2.0):
            raise BusConfigError(f"protocol must be 1 or 2, got {self.protocol!r}")
        if self.baudrate not in SDK_BAUDRATES:
            raise BusConfigError(f"baud rate {self.baudrate} is not one dynamixel_sdk accepts "
                                 f"({', '.join(map(str, SDK_BAUDRATES))})")
        if not self.ids or len(set(self.ids)) != len(self.ids):
            raise BusConfigError(f"servo IDs must be non-empty and distinct, got {self.ids}")
        for i in self.ids:
            if not 0 <= int(i) <= 252:
                raise BusConfigError(f"servo ID {i} outside 0..252")
        if self.retries < 0:
            raise BusConfigError(f"retries must be >= 0, got {self.retries}")
        if not self.latency_timer_ms > 0 or not self.retry_flush_ms >= 0:
            raise BusConfigError(f"latency_timer_ms must be > 0 and retry_flush_ms >= 0, got "
                                 f"{self.latency_timer_ms} and {self.retry_flush_ms}")
        if self.timeout_ms is not None and not self.timeout_ms > 0:
            raise BusConfigError(f"timeout_ms must be > 0, got {self.timeout_ms}")
        for sid, name in (self.models or {}).items():
            if name not in MODELS_BY_NAME:
                raise BusConfigError(f"servo {sid}: unknown model {name!r} "
                                     f"(known: {', '.join(sorted(MODELS_BY_NAME))})")
        if self.control_table is not None:
            t = MODELS_BY_NAME.get(self.control_table)
            if t is None:
                raise BusConfigError(f"control_table {self.control_table!r} is not a supported "
                                     f"model (known: {', '.join(sorted(MODELS_BY_NAME))})")
            if t.protocol != self.protocol:
                raise BusConfigError(f"control_table {t.name} is a Protocol {t.protocol:g} "
                                     f"table but the bus is configured for Protocol "
                                     f"{self.protocol:g}")
