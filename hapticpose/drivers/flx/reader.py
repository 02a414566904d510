"""FlX-finger reader: a pyserial thread filling a ring buffer, reconnecting after a cable pull.

Bad lines (framing, checksum, range) are dropped and counted, sequence gaps are counted, and a
pulled cable is counted and retried until the port comes back. `FlxReader.latest` never hands
out a stale sample: past ``max_age_s`` it raises `FlxStaleError`. ``serial`` is imported only here.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np

from hapticpose.drivers.flx.protocol import (
    BASELINE_REASONS,
    COMMANDS,
    MAX_LINE_BYTES,
    FlxError,
    FlxFrame,
    FlxFrameError,
    FlxStatus,
    parse_line,
)
from hapticpose.drivers.threads import start_daemon, stop_daemon


class FlxStaleError(FlxError):
    """No sample newer than the allowed age (sensor unplugged, stalled or not started)."""


class FlxPortError(FlxError):
    """The sensor's port cannot be opened at start."""


@dataclass
class FlxConfig:
    """How to read the FlX-finger Arduino.

    Attributes:
        port: serial device (``/dev/ttyUSB1`` or an emulator's pty).
        baudrate: the firmware's rate (115200).
        read_timeout_s: pyserial read timeout (bounds how fast `stop` returns).
        write_timeout_s: pyserial write timeout for host commands.
        reconnect_interval_s: wait between attempts to reopen a lost port.
        buffer_size: samples kept in the ring buffer.
        max_age_s: `latest` refuses samples older than this.
        command_timeout_s: how long `zero` waits for the device's baseline report.
    """

    port: str
    baudrate: int = 115200
    read_timeout_s: float = 0.02
    write_timeout_s: float = 0.5
    reconnect_interval_s: float = 0.1
    buffer_size: int = 512
    max_age_s: float = 0.25
    command_timeout_s: float = 1.0


@dataclass
class FlxStats:
    """Counted, recovered events."""

    frames: int = 0
    bad_frames: int = 0
    sequence_gaps: int = 0
    lost_frames: int = 0
    disconnects: int = 0
    reconnects: int = 0


@dataclass(frozen=True)
class FlxSample:
    """A frame with the host time it arrived (``time.monotonic()`` seconds)."""

    host_time: float
    frame: FlxFrame


@dataclass(frozen=True)
class FlxCalibration:
    """The 100 g reference calibration: counts V_o each pad reads under the reference mass.

    Attributes:
        v_o: (2,) counts per pad under ``mass_g`` (relative to the baseline).
        mass_g: the reference mass, grams.
    """

    v_o: tuple[float, float]
    mass_g: float = 100.0

    def to_grams(self, counts: np.ndarray) -> np.ndarray:
        """(..., 2) counts → (..., 2) grams, linear through the reference point."""
        c = np.asarray(counts, dtype=np.float64)
        if c.shape[-1:] != (2,):
            raise ValueError(f"counts must have a last axis of 2, got {c.shape}")
        return c * (self.mass_g / np.asarray(self.v_o, dtype=np.float64))


def reference_calibration(counts: np.ndarray, mass_g: float = 100.0,
                          min_counts: float = 5.0) -> FlxCalibration:
    """V_o from samples taken with the reference mass on both pads.

    Args:
        counts: (N, 2) baseline-relative counts under the reference mass.
        mass_g: the reference mass.
        min_counts: a pad reading less than this did not feel the mass.

    Raises:
        FlxError: no samples, or a pad that did not respond.
    """
    c = np.asarray(counts, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or len(c) == 0:
        raise FlxError(f"reference calibration needs (N, 2) counts, got shape {c.shape}")
    v = np.median(c, axis=0)
    for k in range(2):
        if not abs(v[k]) >= min_counts:
            raise FlxError(f"pad {k + 1} reads {v[k]:.1f} counts under {mass_g:g} g; is the "
                           f"mass on it and the sensor zeroed without load?")
    return FlxCalibration((float(v[0]), float(v[1])), float(mass_g))


class FlxReader:
    """Background reader of the FlX-finger line stream.

    Args:
        config: see `FlxConfig`.
    """

    def __init__(self, config: FlxConfig):
        self.config = config
        self.stats = FlxStats()
        self.buffer: collections.deque[FlxSample] = collections.deque(maxlen=config.buffer_size)
        self.last_status: dict[str, FlxStatus] = {}
        self._ser = None
        self._ser_lock = threading.Lock()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_seq: int | None = None
        self._partial = bytearray()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> FlxReader:
        """Open the port and start the thread.

        Raises:
            FlxPortError: the port cannot be opened now.
        """
        if self._thread is not None:
            return self
        if not self._open():
            raise FlxPortError(f"cannot open FlX sensor port {self.config.port}")
        self._stop.clear()
        self._thread = start_daemon(None, self._run, "FlxReader")
        return self

    def stop(self) -> None:
        """Stop the thread and close the port (safe to call twice)."""
        stop_daemon(self._stop, self._thread)
        self._thread = None
        self._close()

    def __enter__(self) -> FlxReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _open(self) -> bool:
        import serial

        try:
            ser = serial.Serial(self.config.port, self.config.baudrate,
                                timeout=self.config.read_timeout_s,
                                write_timeout=self.config.write_timeout_s)
        except (serial.SerialException, OSError, ValueError):
            return False
        with self._ser_lock:
            self._ser = ser
        self._partial.clear()
        self._last_seq = None
        return True

    def _close(self) -> None:
        with self._ser_lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - a dead port may fail to close
                pass

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        import termios

        import serial

        errors = (serial.SerialException, OSError, termios.error, TypeError, AttributeError)
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                if self._stop.wait(self.config.reconnect_interval_s):
                    break
                if self._open():
                    self.stats.reconnects += 1
                continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except errors:
                self.stats.disconnects += 1
                self._close()
                continue
            if data:
                self.feed(data, time.monotonic())

    def feed(self, data: bytes, host_time: float) -> None:
        """Split ``data`` into lines and take in each (the thread calls this; tests may too)."""
        self._partial += data
        while True:
            nl = self._partial.find(b"\n")
            if nl < 0:
                if len(self._partial) > MAX_LINE_BYTES:
                    self.stats.bad_frames += 1
                    self._partial.clear()
                return
            line = bytes(self._partial[:nl])
            del self._partial[:nl + 1]
            self._take_line(line, host_time)

    def _take_line(self, line: bytes, host_time: float) -> None:
        try:
            item = parse_line(line)
        except FlxFrameError:
            self.stats.bad_frames += 1
            return
        if isinstance(item, FlxStatus):
            with self._cond:
                self.last_status[item.kind] = item
                self._cond.notify_all()
            return
        if self._last_seq is not None:
            gap = (item.seq - self._last_seq - 1) % 65536
            if gap:
                self.stats.sequence_gaps += 1
                self.stats.lost_frames += gap
        self._last_seq = item.seq
        with self._cond:
            self.buffer.append(FlxSample(host_time, item))
            self.stats.frames += 1
            self._cond.notify_all()

    # ------------------------------------------------------------------ API
    def latest(self, max_age_s: float | None = None) -> FlxSample:
        """The newest sample.

        Raises:
            FlxStaleError: none arrived within ``max_age_s`` (default from the config).
        """
        age = self.config.max_age_s if max_age_s is None else max_age_s
        with self._cond:
            s = self.buffer[-1] if self.buffer else None
        now = time.monotonic()
        if s is None or now - s.host_time > age:
            what = "no sample yet" if s is None else f"last sample {now - s.host_time:.3f} s old"
            raise FlxStaleError(f"FlX sensor on {self.config.port}: {what} (limit {age:g} s; "
                                f"{self.stats.disconnects} disconnects, "
                                f"{self.stats.bad_frames} bad frames)")
        return s

    def wait_for_sample(self, timeout_s: float = 1.0) -> FlxSample:
        """Block until a sample newer than the call arrives."""
        t0 = time.monotonic()
        with self._cond:
            ok = self._cond.wait_for(lambda: bool(self.buffer) and self.buffer[-1].host_time >= t0,
                                     timeout=timeout_s)
        if not ok:
            raise FlxStaleError(f"FlX sensor on {self.config.port}: no sample within "
                                f"{timeout_s:g} s")
        return self.buffer[-1]

    def samples_since(self, host_time: float) -> list[FlxSample]:
        """Buffered samples that arrived after ``host_time``."""
        with self._cond:
            return [s for s in self.buffer if s.host_time > host_time]

    def send(self, command: str) -> None:
        """Send a host command (`COMMANDS` key)."""
        import termios

        import serial

        with self._ser_lock:
            ser = self._ser
            if ser is None:
                raise FlxError(f"FlX sensor on {self.config.port} is disconnected")
            try:
                # No flush(): tcdrain has no timeout and would hang on a stalled USB device.
                ser.write(COMMANDS[command])
            except (serial.SerialException, OSError, termios.error) as exc:
                raise FlxError(f"FlX sensor on {self.config.port}: write failed ({exc})") from None

    def zero(self) -> tuple[int, int]:
        """Zero the baseline on the device now (no load on the pads!); returns the new baseline.

        Raises:
            FlxError: the device did not confirm within ``command_timeout_s``.
        """
        with self._cond:
            before = self.last_status.get("baseline")
        self.send("zero")
        deadline = time.monotonic() + self.config.command_timeout_s

        def confirmed() -> bool:
            s = self.last_status.get("baseline")
            return s is not None and s is not before and \
                s.values["reason"] == BASELINE_REASONS.index("zero")

        with self._cond:
            ok = self._cond.wait_for(confirmed, timeout=max(0.0, deadline - time.monotonic()))
            status = self.last_status.get("baseline")
        if not ok or status is None:
            raise FlxError(f"FlX sensor on {self.config.port} did not confirm zeroing within "
                           f"{self.config.command_timeout_s:g} s (old firmware?)")
        return (status.values["base1"], status.values["base2"])

    def collect(self, duration_s: float) -> np.ndarray:
        """(N, 2) baseline-relative counts of the samples arriving over ``duration_s``."""
        t0 = time.monotonic()
        time.sleep(duration_s)
        return np.array([s.frame.counts for s in self.samples_since(t0)],
                        dtype=np.float64).reshape(-1, 2)

    def calibrate_reference(self, duration_s: float = 1.0, mass_g: float = 100.0) -> FlxCalibration:
        """The 100 g reference calibration from samples over ``duration_s`` (mass on both pads)."""
        return reference_calibration(self.collect(duration_s), mass_g)
