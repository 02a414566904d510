"""An FlX-finger Arduino emulator on a pseudo-terminal: the firmware's line stream and commands."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hapticpose.drivers.emulators.pty_device import PtyDevice
from hapticpose.drivers.flx.protocol import (
    BASELINE_REASONS,
    FlxFrame,
    FlxStatus,
    encode_frame,
    encode_status,
)

FIRMWARE_VERSION = 100


@dataclass
class FlxFaults:
    """Faults to inject.

    Attributes:
        corrupt_lines: the next N sample lines get a wrong checksum.
        skip_lines: the next N samples are not sent (sequence gap).
        garbage: raw bytes sent once, before the next line.
        stall: while true, no lines are sent (sensor hung).
    """

    corrupt_lines: int = 0
    skip_lines: int = 0
    garbage: bytes = b""
    stall: bool = False


class FlxEmulator(PtyDevice):
    """Streams ``$FLX`` lines at ``rate_hz`` and answers ``Z``/``B``/``I`` like the firmware.

    Args:
        rate_hz: sample rate.
        rng: noise source (seeded by the caller).
        noise_counts: standard deviation of the ADC noise.
        rest_counts: (2,) raw counts with no contact.
        link_dir: where the stable port symlink goes.

    Attributes:
        force_counts: (2,) extra counts from contact; set it to simulate pressing the pads.
    """

    def __init__(self, *, rate_hz: float = 100.0, rng: np.random.Generator | None = None,
                 noise_counts: float = 0.5, rest_counts: tuple[int, int] = (120, 135),
                 link_dir: str | Path | None = None, faults: FlxFaults | None = None):
        self.rate_hz = rate_hz
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.noise_counts = noise_counts
        self.rest = np.asarray(rest_counts, dtype=np.float64)
        self.force_counts = np.zeros(2)
        self.baseline = (0, 0)  # "EEPROM": survives reconnects, as the firmware's does
        self.faults = faults or FlxFaults()
        self.seq = 0
        self.sent = 0
        self._boot = time.monotonic()
        self._rx = bytearray()
        super().__init__(link_dir=link_dir, name="flx", tick_s=1.0 / rate_hz)
        self._boot_message()

    def _boot_message(self) -> None:
        self._boot = time.monotonic()
        self.write(encode_status(FlxStatus("identity", {"firmware": FIRMWARE_VERSION,
                                                        "rate_hz": int(self.rate_hz)})))
        self._report_baseline("boot")

    def on_reconnect(self) -> None:  # noqa: D102 - the Arduino resets when the port opens
        self._rx.clear()
        self.seq = 0
        self._boot_message()

    def _raw(self) -> tuple[int, int]:
        v = self.rest + self.force_counts + self.rng.normal(0.0, self.noise_counts, 2)
        v = np.clip(np.round(v), 0, 1023).astype(int)
        return int(v[0]), int(v[1])

    def _report_baseline(self, reason: str) -> None:
        self.write(encode_status(FlxStatus("baseline", {
            "base1": self.baseline[0], "base2": self.baseline[1],
            "reason": BASELINE_REASONS.index(reason)})))

    def on_bytes(self, data: bytes) -> None:  # noqa: D102
        self._rx += data
        while b"\n" in self._rx:
            nl = self._rx.index(b"\n")
            cmd = bytes(self._rx[:nl]).strip()
            del self._rx[:nl + 1]
            if cmd == b"Z":
                raws = np.array([self._raw() for _ in range(8)])
                self.baseline = tuple(int(v) for v in np.round(raws.mean(axis=0)))
                self._report_baseline("zero")
            elif cmd == b"B":
                self._report_baseline("query")
            elif cmd == b"I":
                self.write(encode_status(FlxStatus("identity", {"firmware": FIRMWARE_VERSION,
                                                                "rate_hz": int(self.rate_hz)})))

    def on_tick(self) -> None:  # noqa: D102
        f = self.faults
        if f.stall:
            return
        raw = self._raw()
        frame = FlxFrame(self.seq, int((time.monotonic() - self._boot) * 1000) % 2**32, raw,
                         self.baseline)
        self.seq = (self.seq + 1) % 65536
        if f.skip_lines > 0:
            f.skip_lines -= 1
            return
        line = encode_frame(frame)
        if f.corrupt_lines > 0:
            f.corrupt_lines -= 1
            cs = line[-3:-1]
            line = line[:-3] + (b"00" if cs != b"00" else b"11") + b"\n"
        if f.garbage:
            line, f.garbage = f.garbage + line, b""
        self.sent += 1
        self.write(line)
