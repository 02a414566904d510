"""`DynamixelBus`: the hand's servos over the real ``dynamixel_sdk`` (Protocol 1.0 and 2.0).

Protocol 2.0 reads every servo's state with one SYNC_READ and writes goals with SYNC_WRITE;
Protocol 1.0 has no sync read, so each servo is read on its own (and written on its own, so
every write gets a status packet whose error bits are checked). Timeouts and retries come from
`BusConfig` and are never the SDK's hidden defaults. The SDK is imported only when the bus
opens (`BusConfig` in `config`, the port handler in `port`, the meaning of status packets in
`wire`, ``hand probe`` in `probe`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hapticpose.drivers.dynamixel.config import BusConfig
from hapticpose.drivers.dynamixel.errors import (
    BusConfigError,
    PortError,
    ServoCommandError,
    ServoCommError,
    WrongProtocolError,
)
from hapticpose.drivers.dynamixel.port import ReplyOverrun, make_port_handler
from hapticpose.drivers.dynamixel.tables import (
    MODELS,
    MODELS_BY_NAME,
    P2_HARDWARE_ERROR_BITS,
    ModelTable,
    Register,
    decode_bits,
    decode_load,
    supported_models,
)
from hapticpose.drivers.dynamixel.wire import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    check_error_byte,
    check_stuffing,
    from_le,
    is_command_error,
    le_bytes,
)

__all__ = ["BusConfig", "BusStats", "DynamixelBus", "ServoState"]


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
        port = make_port_handler(dynamixel_sdk, cfg)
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
        """
        ok, value = self._attempts(attempt)
        if ok:
            return value
        raise exhausted(value)

    def _attempts(self, attempt: Callable[[], tuple[int, Any]]) -> tuple[bool, Any]:
        """The retry loop of every transaction.

        ``(True, value)``, or ``(False, kind)`` of the last failure once all ``retries + 1``
        attempts failed.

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
                    return True, value
                kind = self._count_failure(result)
            return False, kind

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

    def _check_error_byte(self, sid: int, error: int, *, raise_hardware: bool = True) -> None:
        check_error_byte(self.config.protocol, self.config.port, sid, error,
                         hardware_faults=lambda: self.hardware_faults(sid),
                         raise_hardware=raise_hardware)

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
            if result == COMM_SUCCESS and len(data) != size and \
                    not is_command_error(self.config.protocol, error):
                result = COMM_RX_CORRUPT
            return result, (data, error)

        data, error = self._with_retries(
            attempt, lambda kind: self._comm_error(sid, kind, f"READ {size} bytes at {address}"))
        self._check_error_byte(sid, error, raise_hardware=raise_hardware)
        return list(data)

    def _write_bytes(self, sid: int, address: int, data: list[int], *,
                     raise_hardware: bool = True) -> None:
        """Individual WRITE with a status reply, with retries."""
        check_stuffing(self.config.protocol, sid, [address & 0xFF, address >> 8, *data])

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
                if res == COMM_SUCCESS and len(data) != size and \
                        not is_command_error(self.config.protocol, error):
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

        def attempt() -> tuple[int, Any]:
            out = self._sdk_call(ph.ping, self._port, sid)
            return (COMM_RX_CORRUPT, None) if out is None else (out[1], None)

        return self._attempts(attempt)[0]

    def read(self, reg: Register, ids: tuple[int, ...] | None = None) -> dict[int, int]:
        """Raw unsigned value of ``reg`` for each servo (SYNC_READ on 2.0, READ each on 1.0)."""
        ids = tuple(ids or self.config.ids)
        spans = {sid: self._table(sid).address(reg) for sid in ids}
        if self.config.protocol == 2.0 and len(set(spans.values())) == 1:
            addr, size = next(iter(spans.values()))
            replies = self._sync_read_bytes(ids, addr, size)
            for sid in ids:
                self._check_error_byte(sid, replies[sid][1])
            return {sid: from_le(replies[sid][0]) for sid in ids}
        return {sid: from_le(self._read_bytes(sid, *spans[sid])) for sid in ids}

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
            pos.append(from_le(data[sid][pa - start:pa - start + ps], signed=ps == 4))
            stored = from_le(data[sid][la - start:la - start + ls])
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
                param += [sid] + le_bytes(v, size)
            check_stuffing(self.config.protocol, next(iter(items)),
                           [addr & 0xFF, addr >> 8, size & 0xFF, size >> 8, *param])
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
            self._write_bytes(sid, addr, le_bytes(v, size), raise_hardware=raise_hardware)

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
