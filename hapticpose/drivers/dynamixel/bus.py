"""`DynamixelBus`: the hand's servos over the real ``dynamixel_sdk`` (Protocol 1.0 and 2.0).

Protocol 2.0 reads every servo's state with one SYNC_READ and writes goals with SYNC_WRITE;
Protocol 1.0 has no sync read, so each servo is read on its own (and written on its own, so
every write gets a status packet whose error bits are checked). Timeouts and retries come from
`BusConfig` and are never the SDK's hidden defaults. The SDK is imported only in this module.
"""

from __future__ import annotations

import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hapticpose.drivers.dynamixel.errors import (
    BusConfigError,
    PortError,
    ServoCommandError,
    ServoCommError,
    ServoHardwareError,
    WrongProtocolError,
)
from hapticpose.drivers.dynamixel.tables import (
    MODELS,
    MODELS_BY_NAME,
    P1_ERROR_BITS,
    P1_HARDWARE_BITS,
    P2_ALERT_BIT,
    P2_ERROR_NUMBERS,
    P2_HARDWARE_ERROR_BITS,
    SDK_BAUDRATES,
    LoadUnit,
    LoadUnitError,
    ModelTable,
    Register,
    decode_bits,
    decode_load,
    supported_models,
)

#: dynamixel_sdk result codes (copied as data so the module imports without the SDK).
COMM_SUCCESS = 0
COMM_RX_TIMEOUT = -3001
COMM_RX_CORRUPT = -3002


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


@dataclass
class BusStats:
    """Counted, recovered events of the link."""

    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    corrupt: int = 0


@dataclass(frozen=True)
class ServoState:
    """One read of every servo.

    Attributes:
        time: ``time.monotonic()`` seconds when the read finished.
        ids: (n,) servo IDs in bus order.
        position: (n,) raw present position.
        load: (n,) signed load counts (Present Current or Present Load, by model; see
            `ModelTable.load_scale` for the physical unit of one count).
        load_register: (n,) the load register as stored (unsigned, before decoding).
    """

    time: float
    ids: tuple[int, ...]
    position: np.ndarray
    load: np.ndarray
    load_register: np.ndarray


def _le_bytes(value: int, size: int) -> list[int]:
    return [(int(value) >> (8 * k)) & 0xFF for k in range(size)]


def _from_le(data: Any, signed: bool = False) -> int:
    value = 0
    for k, b in enumerate(data):
        value |= (int(b) & 0xFF) << (8 * k)
    if signed and data and value & (1 << (8 * len(data) - 1)):
        value -= 1 << (8 * len(data))
    return value


class DynamixelBus:
    """The servos of one hand on one serial port.

    Args:
        config: see `BusConfig`.

    Use as a context manager, or call `open` / `close`. Methods raise only `DynamixelError`
    subclasses: `PortError`, `ServoCommError` (after every retry), `WrongProtocolError`,
    `ServoHardwareError` (overload, overheating, voltage), `ServoCommandError`.
    """

    def __init__(self, config: BusConfig):
        config.validate()
        self.config = config
        self.stats = BusStats()
        self.tables: dict[int, ModelTable] = {}
        #: Model number each servo reported at `detect` (differs from its table's when the
        #: table came from `BusConfig.control_table`).
        self.reported_models: dict[int, int] = {}
        self._port: Any = None
        self._ph: Any = None
        self._sdk: Any = None
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ lifecycle
    @property
    def is_open(self) -> bool:
        """Whether the port is open."""
        return self._port is not None

    def open(self, *, detect: bool = True) -> DynamixelBus:
        """Open the port and (by default) PING every servo to learn its model.

        Raises:
            PortError: the port does not exist or cannot be opened.
            ServoCommError / WrongProtocolError: a servo does not answer.
            BusConfigError: a servo's model is unknown or of the other protocol.
        """
        import termios

        import dynamixel_sdk
        import serial

        self._sdk = dynamixel_sdk
        self._serial_errors = (serial.SerialException, OSError, termios.error)
        cfg = self.config
        port = _make_port_handler(dynamixel_sdk, cfg)
        try:
            ok = port.openPort()
        except (serial.SerialException, OSError) as exc:
            raise PortError(f"cannot open {cfg.port}: {exc}") from None
        if not ok:
            raise PortError(f"cannot open {cfg.port} at {cfg.baudrate} baud")
        self._port = port
        self._ph = dynamixel_sdk.PacketHandler(float(cfg.protocol))
        if float(self._ph.getProtocolVersion()) != float(cfg.protocol):
            self.close()
            raise BusConfigError(f"dynamixel_sdk gave protocol {self._ph.getProtocolVersion()}, "
                                 f"asked for {cfg.protocol}")
        try:
            if cfg.models:
                self.tables = {int(i): MODELS_BY_NAME[n] for i, n in cfg.models.items()}
                self._check_tables()
            if detect:
                self.detect()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Close the port (safe to call twice)."""
        port, self._port = self._port, None
        if port is not None:
            try:
                port.closePort()
            except Exception:  # noqa: BLE001 - closing a dead port must not raise
                pass

    def __enter__(self) -> DynamixelBus:
        if not self.is_open:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_tables(self) -> None:
        for sid in self.config.ids:
            if sid not in self.tables:
                raise BusConfigError(f"servo {sid}: no model given or detected")
            t = self.tables[sid]
            if t.protocol != self.config.protocol:
                raise BusConfigError(f"servo {sid} is a {t.name} (Protocol {t.protocol}) but the "
                                     f"bus is configured for Protocol {self.config.protocol}")

    def detect(self) -> dict[int, ModelTable]:
        """PING every configured servo and look up its control table."""
        cfg = self.config
        for sid in cfg.ids:
            number = self.ping(sid)
            self.reported_models[sid] = number
            want = (cfg.models or {}).get(sid)
            if number not in MODELS:
                # A servo named in `models` or a `control_table` uses that (compatible) table.
                compatible = want or cfg.control_table
                if compatible is None:
                    raise BusConfigError(
                        f"servo {sid} on {cfg.port} reports model number {number}, which has no "
                        f"control table in hapticpose; supported (Protocol {cfg.protocol:g}): "
                        f"{supported_models(cfg.protocol)}; if it shares one of these tables, "
                        f"name it in the rig TOML's [bus] table, e.g. control_table = "
                        f"\"{'XM430-W350' if cfg.protocol == 2.0 else 'MX-28'}\" "
                        f"(hand probe: --control-table)")
                self.tables[sid] = MODELS_BY_NAME[compatible]
                continue
            if want and MODELS_BY_NAME[want].model_number != number:
                raise BusConfigError(f"servo {sid} is a {MODELS[number].name}, config says {want}")
            self.tables[sid] = MODELS[number]
        self._check_tables()
        return dict(self.tables)

    # ------------------------------------------------------------------ transport
    def _require_open(self) -> None:
        if self._port is None:
            raise PortError(f"{self.config.port}: bus is not open")

    def _sdk_call(self, fn: Any, *args: Any) -> Any:
        """One SDK call; serial failures become `PortError`, SDK parse crashes a corrupt reply."""
        self._require_open()
        # A failed earlier transaction can leave the SDK's busy flag set (COMM_PORT_BUSY forever).
        self._port.is_using = False
        try:
            return fn(*args)
        except self._serial_errors as exc:
            raise PortError(f"{self.config.port}: link lost ({exc})") from None
        except (IndexError, ValueError, TypeError, KeyError, ReplyOverrun):
            # The SDK indexes into short or garbled status packets without checking.
            return None

    def _before_retry(self) -> None:
        # A late reply to the failed attempt must not be taken as the answer to the retry:
        # wait for it to arrive, then discard it.
        self.stats.retries += 1
        if self.config.retry_flush_ms > 0:
            time.sleep(self.config.retry_flush_ms / 1e3)
        try:
            self._port.clearPort()
        except self._serial_errors as exc:
            raise PortError(f"{self.config.port}: link lost ({exc})") from None

    def _with_retries(self, attempt: Callable[[], tuple[int, Any]],
                      exhausted: Callable[[str], Exception]) -> Any:
        """Run one transaction ``attempt`` until it succeeds, at most ``retries + 1`` times.

        Args:
            attempt: one try; returns ``(sdk_result, value)``, ``value`` kept on success.
            exhausted: builds the error to raise from the last failure's kind
                (``timeout`` / ``corrupt``) once every attempt failed.

        Every attempt is counted in `stats`; before each retry a late reply is flushed.
        """
        with self._lock:
            kind = "timeout"
            for n in range(self.config.retries + 1):
                if n:
                    self._before_retry()
                self.stats.transactions += 1
                result, value = attempt()
                if result == COMM_SUCCESS:
                    return value
                kind = self._count_failure(result)
            raise exhausted(kind)

    def _count_failure(self, result: int) -> str:
        if result == COMM_RX_TIMEOUT:
            self.stats.timeouts += 1
            return "timeout"
        self.stats.corrupt += 1
        return "corrupt"

    def _comm_error(self, sid: int, kind: str, what: str) -> ServoCommError:
        p = self.config
        return ServoCommError(
            f"servo {sid} on {p.port}: {'no reply' if kind == 'timeout' else 'corrupt replies'} "
            f"to {what} after {p.retries + 1} attempts (Protocol {p.protocol}, {p.baudrate} baud)",
            servo_id=sid, kind=kind)

    def _is_command_error(self, error: int) -> bool:
        if self.config.protocol == 1.0:
            return bool(error & ~P1_HARDWARE_BITS & 0x7F)
        return bool(error & 0x7F)

    def _check_stuffing(self, sid: int, payload: list[int]) -> None:
        # dynamixel_sdk 4.1.0's txPacket discards addStuffing's result when stuffing changes the
        # length, so an instruction whose bytes contain FF FF FD would go out unstuffed and be
        # misread by the servo. Refuse it rather than send a wrong packet.
        if self.config.protocol == 2.0 and b"\xff\xff\xfd" in bytes(p & 0xFF for p in payload):
            raise BusConfigError(f"servo {sid}: the bytes to write contain FF FF FD, which "
                                 f"dynamixel_sdk 4.1.0 does not byte-stuff; refusing to send")

    def _check_error_byte(self, sid: int, error: int, *, raise_hardware: bool = True) -> None:
        if not error:
            return
        if self.config.protocol == 1.0:
            hw = error & P1_HARDWARE_BITS
            if hw and raise_hardware:
                faults = decode_bits(hw, P1_ERROR_BITS)
                raise ServoHardwareError(f"servo {sid} on {self.config.port} reports "
                                         f"{', '.join(faults)}", servo_id=sid, faults=faults)
            cmd = error & ~P1_HARDWARE_BITS & 0x7F
            if cmd:
                faults = decode_bits(cmd, P1_ERROR_BITS)
                raise ServoCommandError(
                    f"servo {sid} rejected the instruction: {', '.join(faults)}",
                    servo_id=sid, faults=faults)
            return
        number = error & 0x7F
        if number:
            name = P2_ERROR_NUMBERS.get(number, f"error {number}")
            raise ServoCommandError(f"servo {sid} rejected the instruction: {name}",
                                    servo_id=sid, faults=(name,))
        if error & P2_ALERT_BIT and raise_hardware:
            faults = self.hardware_faults(sid)
            raise ServoHardwareError(f"servo {sid} on {self.config.port} reports "
                                     f"{', '.join(faults) or 'a hardware alert'}",
                                     servo_id=sid, faults=faults)

    def hardware_faults(self, sid: int) -> tuple[str, ...]:
        """Read and decode the X-series Hardware Error Status of ``sid``."""
        addr, size = self._table(sid).address(Register.HARDWARE_ERROR_STATUS)
        data = self._read_bytes(sid, addr, size, raise_hardware=False)
        return decode_bits(data[0], P2_HARDWARE_ERROR_BITS)

    def _table(self, sid: int) -> ModelTable:
        try:
            return self.tables[sid]
        except KeyError:
            raise BusConfigError(f"servo {sid}: model unknown (not detected)") from None

    def _read_bytes(self, sid: int, address: int, size: int, *,
                    raise_hardware: bool = True) -> list[int]:
        """Individual READ of ``size`` bytes, with retries; checks the reply's length."""

        def attempt() -> tuple[int, Any]:
            out = self._sdk_call(self._ph.readTxRx, self._port, sid, address, size)
            if out is None:
                return COMM_RX_CORRUPT, None
            data, result, error = out
            if result == COMM_SUCCESS and len(data) != size and not self._is_command_error(error):
                result = COMM_RX_CORRUPT
            return result, (data, error)

        data, error = self._with_retries(
            attempt, lambda kind: self._comm_error(sid, kind, f"READ {size} bytes at {address}"))
        self._check_error_byte(sid, error, raise_hardware=raise_hardware)
        return list(data)

    def _write_bytes(self, sid: int, address: int, data: list[int], *,
                     raise_hardware: bool = True) -> None:
        """Individual WRITE with a status reply, with retries."""
        self._check_stuffing(sid, [address & 0xFF, address >> 8, *data])

        def attempt() -> tuple[int, Any]:
            out = self._sdk_call(self._ph.writeTxRx, self._port, sid, address, len(data), data)
            return (COMM_RX_CORRUPT, None) if out is None else (out[0], out[1])

        error = self._with_retries(
            attempt,
            lambda kind: self._comm_error(sid, kind, f"WRITE {len(data)} bytes at {address}"))
        self._check_error_byte(sid, error, raise_hardware=raise_hardware)

    def _sync_read_bytes(self, ids: tuple[int, ...], address: int, size: int
                         ) -> dict[int, tuple[list[int], int]]:
        """Protocol 2.0 SYNC_READ; returns ``{id: (data, error_byte)}``. Retries the whole read."""
        failed: list[int] = []

        def attempt() -> tuple[int, Any]:
            result = self._sdk_call(self._ph.syncReadTx, self._port, address, size, list(ids),
                                    len(ids), False)
            if result != COMM_SUCCESS:
                return (COMM_RX_CORRUPT if result is None else result), None
            replies: dict[int, tuple[list[int], int]] = {}
            for sid in ids:
                out = self._sdk_call(self._ph.readRx, self._port, sid, size)
                data, res, error = ([], COMM_RX_CORRUPT, 0) if out is None else out
                if res == COMM_SUCCESS and len(data) != size and not self._is_command_error(error):
                    res = COMM_RX_CORRUPT
                if res != COMM_SUCCESS:
                    failed.append(sid)
                    return res, None
                replies[sid] = (list(data), error)
            return COMM_SUCCESS, replies

        def exhausted(kind: str) -> Exception:
            # Name the servo that failed most often (a reply cut short by a slow host can make
            # a healthy servo miss once), and every servo that failed at all.
            worst = max(dict.fromkeys(failed or [ids[0]]), key=failed.count)
            others = sorted(set(failed) - {worst})
            also = f"; also failed: servo {', '.join(map(str, others))}" if others else ""
            return self._comm_error(worst, kind, f"SYNC_READ {size} bytes at {address}{also}")

        return self._with_retries(attempt, exhausted)

    # ------------------------------------------------------------------ public API
    def ping(self, sid: int) -> int:
        """PING ``sid``; returns its model number.

        Raises:
            WrongProtocolError: it does not answer this protocol but answers the other one.
            ServoCommError: it does not answer at all.
        """

        def attempt() -> tuple[int, Any]:
            out = self._sdk_call(self._ph.ping, self._port, sid)
            return (COMM_RX_CORRUPT, None) if out is None else (out[1], (out[0], out[2]))

        def exhausted(kind: str) -> Exception:
            other = 1.0 if self.config.protocol == 2.0 else 2.0
            if kind == "timeout" and self._answers_protocol(sid, other):
                return WrongProtocolError(
                    f"servo {sid} on {self.config.port} answers Protocol {other}, not the "
                    f"configured Protocol {self.config.protocol}", servo_id=sid, kind="protocol")
            return self._comm_error(sid, kind, "PING")

        number, error = self._with_retries(attempt, exhausted)
        # A 2.0 PING reply's alert bit must not stop detection: faults surface on the next read.
        self._check_error_byte(sid, error, raise_hardware=False)
        return int(number)

    def _answers_protocol(self, sid: int, protocol: float) -> bool:
        # As many tries as a transaction gets: one late reply must not hide the real cause.
        ph = self._sdk.PacketHandler(protocol)
        for n in range(self.config.retries + 1):
            if n:
                self._before_retry()
            out = self._sdk_call(ph.ping, self._port, sid)
            if out is not None and out[1] == COMM_SUCCESS:
                return True
        return False

    def read(self, reg: Register, ids: tuple[int, ...] | None = None) -> dict[int, int]:
        """Raw unsigned value of ``reg`` for each servo (SYNC_READ on 2.0, READ each on 1.0)."""
        ids = tuple(ids or self.config.ids)
        spans = {sid: self._table(sid).address(reg) for sid in ids}
        if self.config.protocol == 2.0 and len(set(spans.values())) == 1:
            addr, size = next(iter(spans.values()))
            replies = self._sync_read_bytes(ids, addr, size)
            for sid in ids:
                self._check_error_byte(sid, replies[sid][1])
            return {sid: _from_le(replies[sid][0]) for sid in ids}
        return {sid: _from_le(self._read_bytes(sid, *spans[sid])) for sid in ids}

    def read_state(self) -> ServoState:
        """Present position and load of every servo in one bus cycle.

        Returns:
            `ServoState` with (n,) arrays in `BusConfig.ids` order.
        """
        ids = tuple(self.config.ids)
        blocks = {sid: self._table(sid).state_block for sid in ids}
        if self.config.protocol == 2.0 and len(set(blocks.values())) == 1:
            addr, size = blocks[ids[0]]
            replies = self._sync_read_bytes(ids, addr, size)
            for sid in ids:
                self._check_error_byte(sid, replies[sid][1])
            data = {sid: replies[sid][0] for sid in ids}
        else:
            data = {sid: self._read_bytes(sid, *blocks[sid]) for sid in ids}
        pos, load, register = [], [], []
        for sid in ids:
            t = self.tables[sid]
            start = t.state_block[0]
            pa, ps = t.address(Register.PRESENT_POSITION)
            la, ls = t.address(Register.PRESENT_LOAD)
            pos.append(_from_le(data[sid][pa - start:pa - start + ps], signed=ps == 4))
            stored = _from_le(data[sid][la - start:la - start + ls])
            register.append(stored)
            load.append(decode_load(stored, t.load_encoding))
        return ServoState(time.monotonic(), ids, np.array(pos, dtype=np.int64),
                          np.array(load, dtype=np.int64), np.array(register, dtype=np.int64))

    def write(self, reg: Register, values: dict[int, int], *, raise_hardware: bool = True) -> None:
        """Write raw ``values`` (``{id: value}``) to ``reg``.

        Protocol 2.0 uses one SYNC_WRITE (no status packets: errors show on the next read);
        Protocol 1.0 writes each servo and checks its status packet.
        """
        if not values:
            return
        items = {int(k): int(v) for k, v in values.items()}
        for sid, v in items.items():
            t = self._table(sid)
            _, size = t.address(reg)
            if reg is Register.GOAL_POSITION and not 0 <= v <= t.position_max:
                raise BusConfigError(f"servo {sid} ({t.name}): goal position {v} outside "
                                     f"0..{t.position_max}")
            if not 0 <= v < (1 << (8 * size)):
                raise BusConfigError(f"servo {sid}: value {v} does not fit {reg.value} "
                                     f"({size} bytes)")
            if reg in t.eeprom and self.config.protocol == 2.0:
                torque = self._read_bytes(sid, *t.address(Register.TORQUE_ENABLE),
                                          raise_hardware=False)[0]
                if torque:
                    raise ServoCommandError(f"servo {sid}: {reg.value} is in EEPROM; turn torque "
                                            f"off before writing it", servo_id=sid,
                                            faults=("torque on",))
        spans = {sid: self._table(sid).address(reg) for sid in items}
        if self.config.protocol == 2.0 and len(set(spans.values())) == 1 and \
                reg not in self._table(next(iter(items))).eeprom:
            addr, size = next(iter(spans.values()))
            param: list[int] = []
            for sid, v in items.items():
                param += [sid] + _le_bytes(v, size)
            self._check_stuffing(next(iter(items)), [addr & 0xFF, addr >> 8, size & 0xFF,
                                                     size >> 8, *param])
            with self._lock:
                self.stats.transactions += 1
                result = self._sdk_call(self._ph.syncWriteTxOnly, self._port, addr, size,
                                        param, len(param))
            if result != COMM_SUCCESS:
                raise PortError(f"{self.config.port}: SYNC_WRITE of {reg.value} failed "
                                f"(SDK result {result})")
            return
        for sid, v in items.items():
            addr, size = spans[sid]
            self._write_bytes(sid, addr, _le_bytes(v, size), raise_hardware=raise_hardware)

    def reboot(self, sid: int) -> None:
        """REBOOT a Protocol 2.0 servo: clears its hardware error (it comes back torque off).

        Raises:
            BusConfigError: on Protocol 1.0 (no REBOOT instruction).
        """
        if self.config.protocol != 2.0:
            raise BusConfigError(f"servo {sid}: REBOOT needs Protocol 2.0; power-cycle 1.0 servos")

        def attempt() -> tuple[int, Any]:
            out = self._sdk_call(self._ph.reboot, self._port, sid)
            return (COMM_RX_CORRUPT, None) if out is None else (out[0], out[1])

        error = self._with_retries(attempt, lambda kind: self._comm_error(sid, kind, "REBOOT"))
        self._check_error_byte(sid, error, raise_hardware=False)

    def set_torque(self, enabled: bool, ids: tuple[int, ...] | None = None) -> None:
        """Torque on/off for ``ids`` (default all)."""
        ids = tuple(ids or self.config.ids)
        self.write(Register.TORQUE_ENABLE, {sid: int(bool(enabled)) for sid in ids},
                   raise_hardware=enabled)

    def write_goal_positions(self, goals: dict[int, int], *, raise_hardware: bool = True) -> None:
        """Raw goal positions, ``{id: position}``."""
        self.write(Register.GOAL_POSITION, goals, raise_hardware=raise_hardware)


#: Extra time past the reply timeout after which a port that keeps streaming is cut off, ms.
REPLY_OVERRUN_MS = 20.0


class ReplyOverrun(Exception):  # noqa: N818 - internal signal, never escapes the bus
    """Raised inside the SDK's receive loop to end it; `DynamixelBus` counts it as corrupt."""


def _make_port_handler(sdk: Any, cfg: BusConfig) -> Any:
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


def _physical(table: ModelTable, counts: int, unit: LoadUnit) -> float | None:
    try:
        return round(table.load_to(counts, unit), 3)
    except LoadUnitError:
        return None


def probe(config: BusConfig) -> dict[str, Any]:
    """PING every servo and read each once (``hapticpose hand probe``).

    Returns:
        ``{"servos": [...], "ms_per_cycle"}``; each servo: ``id``, ``model_number``, ``model``
        (the control table used), ``position`` (raw), ``load`` (signed counts), ``load_register``
        (as stored), ``load_kind`` (``current`` / ``load``), ``load_percent`` (percent of stall
        torque) and ``load_ma`` (mA), each ``None`` when the model's data cannot give it.
        ``ms_per_cycle`` is the time of the one read cycle of all servos.
    """
    with DynamixelBus(config) as bus:
        t0 = time.perf_counter()
        state = bus.read_state()
        ms = (time.perf_counter() - t0) * 1e3
        numbers = dict(bus.reported_models)
        servos = []
        for k, sid in enumerate(state.ids):
            t = bus.tables[sid]
            counts = int(state.load[k])
            servos.append({
                "id": int(sid), "model_number": int(numbers.get(sid, t.model_number)),
                "model": t.name, "position": int(state.position[k]), "load": counts,
                "load_register": int(state.load_register[k]), "load_kind": t.load_kind.value,
                "load_percent": _physical(t, counts, LoadUnit.PERCENT),
                "load_ma": _physical(t, counts, LoadUnit.MILLIAMPERE)})
    return {"servos": servos, "ms_per_cycle": round(ms, 3)}
