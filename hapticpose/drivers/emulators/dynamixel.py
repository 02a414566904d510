"""A Dynamixel bus emulator (Protocol 1.0 or 2.0, several servos) on a pseudo-terminal.

Servos keep a byte-addressed control table laid out from `hapticpose.drivers.dynamixel.tables`,
move towards their goal at a finite speed, and report a load that rises once the finger presses
on an object (a linear contact model), so closed loops behave like a grasp. Faults are injected
through `DynamixelFaults`. Every packet in and out is kept in `trace` for byte-level tests.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from hapticpose.drivers.dynamixel.errors import BusConfigError
from hapticpose.drivers.dynamixel.tables import (
    MODELS_BY_NAME,
    ModelTable,
    Register,
    encode_load,
)
from hapticpose.drivers.emulators.dynamixel_packets import (
    BROADCAST_ID,
    INSTRUCTIONS,
    Instruction,
    PacketParser,
    p1_packet,
    p2_status,
)
from hapticpose.drivers.emulators.pty_device import PtyDevice

#: Control-table size emulated per protocol (bytes).
MEMORY_SIZE = {1.0: 74, 2.0: 147}
#: Address of the ID register per protocol.
ID_ADDRESS = {1.0: 3, 2.0: 7}
P1_OVERLOAD_BIT = 0x20
P1_INSTRUCTION_ERROR = 0x40
P1_RANGE_ERROR = 0x08
P2_ALERT = 0x80
P2_INSTRUCTION_ERROR = 2
P2_ACCESS_ERROR = 7


@dataclass
class ServoSpec:
    """One emulated servo.

    Attributes:
        servo_id: bus ID.
        model: model name (`MODELS_BY_NAME` key).
        position: initial raw position.
        speed_counts_per_s: how fast it moves towards the goal.
        contact_position: raw position where the finger meets the object (``None``: never).
        stiffness: load units per count pressed past contact.
        load_sign: +1 / -1, the finger's sign convention (the published data's are opposite).
        overload_load: |load| above which the servo flags Overload and drops torque
            (``None``: never).
        compliance: fraction of a goal past contact that the finger really moves.
        tendon_taut_position: raw position where the slack tendon becomes taut and a small
            load ``tendon_load`` appears (what offset calibration looks for); ``None``: never.
        tendon_load: that load.
        model_number: the model number PING and address 0 report (``None``: the model's own;
            another value emulates a model hapticpose has no table for, sharing ``model``'s).
    """

    servo_id: int
    model: str = "XM430-W350"
    position: int = 1024
    speed_counts_per_s: float = 3000.0
    contact_position: int | None = 1500
    stiffness: float = 1.0
    load_sign: int = 1
    overload_load: float | None = None
    compliance: float = 0.25
    tendon_taut_position: int | None = None
    tendon_load: float = 20.0
    model_number: int | None = None


@dataclass
class DynamixelFaults:
    """Faults to inject; counters count down as replies are affected.

    Attributes:
        drop_replies: the next N status packets are not sent (no reply).
        corrupt_replies: the next N status packets get a wrong CRC / checksum.
        silent_ids: servos that never answer (missing from the bus).
        garbage_replies: replace the next status packets by these raw byte strings.
        late_replies: the next N status packets are sent ``late_by_s`` late (past the timeout).
    """

    drop_replies: int = 0
    corrupt_replies: int = 0
    silent_ids: set[int] = field(default_factory=set)
    garbage_replies: list[bytes] = field(default_factory=list)
    late_replies: int = 0
    late_by_s: float = 0.02


class EmulatedServo:
    """State of one servo (control table bytes + a little physics)."""

    def __init__(self, spec: ServoSpec, protocol: float):
        self.spec = spec
        if spec.model not in MODELS_BY_NAME:
            raise BusConfigError(f"servo {spec.servo_id}: no control table for model "
                                 f"{spec.model!r} (known: {', '.join(sorted(MODELS_BY_NAME))})")
        self.table: ModelTable = MODELS_BY_NAME[spec.model]
        if self.table.protocol != protocol:
            raise BusConfigError(f"{spec.model} speaks Protocol {self.table.protocol}, not "
                                 f"{protocol}")
        self.protocol = protocol
        self.memory = bytearray(MEMORY_SIZE[protocol])
        self.position = float(spec.position)
        self.error_bits = 0  # P1: status error bits; P2: Hardware Error Status
        self._last = time.monotonic()
        self.model_number = (self.table.model_number if spec.model_number is None
                             else int(spec.model_number))
        self._set(Register.MODEL_NUMBER, self.model_number)
        self.memory[ID_ADDRESS[protocol]] = spec.servo_id
        self._set(Register.GOAL_POSITION, int(spec.position))
        if Register.CURRENT_LIMIT in self.table.registers:
            self._set(Register.CURRENT_LIMIT, 1193)
        self.update()

    def _set(self, reg: Register, value: int) -> None:
        addr, size = self.table.address(reg)
        self.memory[addr:addr + size] = (int(value) & ((1 << (8 * size)) - 1)).to_bytes(size,
                                                                                        "little")

    def get(self, reg: Register) -> int:
        """Raw unsigned register value."""
        addr, size = self.table.address(reg)
        return int.from_bytes(self.memory[addr:addr + size], "little")

    def set_hardware_error(self, bits: int) -> None:
        """Flag hardware faults (the protocol's bits); the servo drops torque like a real one."""
        self.error_bits = bits
        if Register.HARDWARE_ERROR_STATUS in self.table.registers:
            self._set(Register.HARDWARE_ERROR_STATUS, bits)
        if bits:
            self._set(Register.TORQUE_ENABLE, 0)

    def status_error(self) -> int:
        """The error byte this servo puts in every status packet."""
        if self.protocol == 1.0:
            return self.error_bits & 0x7F
        return P2_ALERT if self.error_bits else 0

    def load(self) -> float:
        """Signed load from the contact model."""
        c = self.spec.contact_position
        pressed = 0.0 if c is None else max(0.0, self.position - c)
        taut = self.spec.tendon_taut_position
        base = self.spec.tendon_load if taut is not None and self.position >= taut else 0.0
        if not self.get(Register.TORQUE_ENABLE):
            return 0.0
        return self.spec.load_sign * (base + self.spec.stiffness * pressed)

    def update(self) -> None:
        """Advance the physics to now and refresh the present-value registers."""
        now = time.monotonic()
        dt, self._last = now - self._last, now
        if self.get(Register.TORQUE_ENABLE):
            goal = float(self.get(Register.GOAL_POSITION))
            c = self.spec.contact_position
            if c is not None and goal > c:
                # The object resists: the finger stops a fraction of the way past contact.
                goal = c + self.spec.compliance * (goal - c)
            step = self.spec.speed_counts_per_s * dt
            self.position += max(-step, min(step, goal - self.position))
        self._set(Register.PRESENT_POSITION, int(round(self.position)))
        load = self.load()
        if self.spec.overload_load is not None and abs(load) > self.spec.overload_load:
            self.set_hardware_error(P1_OVERLOAD_BIT)  # Overload is bit 5 in both tables
            load = 0.0
        self._set(Register.PRESENT_LOAD, encode_load(int(round(load)), self.table.load_encoding))

    def in_range(self, addr: int, size: int) -> bool:
        """Whether ``[addr, addr+size)`` lies in the emulated table."""
        return size >= 1 and 0 <= addr and addr + size <= len(self.memory)

    def write(self, addr: int, data: bytes) -> None:
        """Apply a WRITE (goal writes are honoured only with torque on, like the real servo)."""
        self.memory[addr:addr + len(data)] = data


class DynamixelEmulator(PtyDevice):
    """Several emulated servos on one pty, speaking one protocol.

    Args:
        protocol: 1.0 or 2.0.
        servos: the servos on the bus.
        faults: faults to inject (mutable while running).
        link_dir: where the stable port symlink goes (temp dir by default).
        firmware_version: what a 2.0 PING reports.
        trace_limit: packets kept in `trace` (the oldest are forgotten).

    Attributes:
        trace: list of ``("rx" | "tx", bytes)``: instruction packets received, replies sent.
        stats: counters of packets seen, replies sent, faults applied.
    """

    def __init__(self, protocol: float, servos: list[ServoSpec], *,
                 faults: DynamixelFaults | None = None, link_dir: str | Path | None = None,
                 firmware_version: int = 46, trace_limit: int = 10000):
        if protocol not in (1.0, 2.0):
            raise ValueError(f"protocol must be 1.0 or 2.0, got {protocol}")
        self.protocol = float(protocol)
        self.servos = {s.servo_id: EmulatedServo(s, self.protocol) for s in servos}
        self.faults = faults or DynamixelFaults()
        self.firmware_version = firmware_version
        self.parser = PacketParser(self.protocol)
        self.trace: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=trace_limit)
        self.stats = {"packets": 0, "replies": 0, "dropped": 0, "corrupted": 0, "garbage": 0,
                      "late": 0}
        self.lock = threading.Lock()
        super().__init__(link_dir=link_dir, name="dxl", tick_s=None)

    def on_reconnect(self) -> None:  # noqa: D102
        self.parser = PacketParser(self.protocol)

    # ------------------------------------------------------------------ protocol
    def on_bytes(self, data: bytes) -> None:  # noqa: D102
        with self.lock:
            for ins in self.parser.feed(data):
                self.trace.append(("rx", ins.raw))
                self.stats["packets"] += 1
                for reply in self.handle(ins):
                    self._send(reply)

    def _status(self, sid: int, error: int, params: bytes = b"") -> bytes:
        if self.protocol == 2.0:
            return p2_status(sid, error, params)
        return p1_packet(sid, error, params)

    def _send(self, reply: bytes) -> None:
        f = self.faults
        if f.drop_replies > 0:
            f.drop_replies -= 1
            self.stats["dropped"] += 1
            return
        if f.garbage_replies:
            reply = f.garbage_replies.pop(0)
            self.stats["garbage"] += 1
        elif f.corrupt_replies > 0:
            f.corrupt_replies -= 1
            self.stats["corrupted"] += 1
            reply = reply[:-1] + bytes([reply[-1] ^ 0x5A])
        self.trace.append(("tx", reply))
        self.stats["replies"] += 1
        if f.late_replies > 0:
            f.late_replies -= 1
            self.stats["late"] += 1
            timer = threading.Timer(f.late_by_s, self.write, args=(reply,))
            timer.daemon = True
            timer.start()
            return
        self.write(reply)

    def _answering(self, sid: int) -> EmulatedServo | None:
        s = self.servos.get(sid)
        if s is None or sid in self.faults.silent_ids:
            return None
        s.update()
        return s

    def handle(self, ins: Instruction) -> list[bytes]:
        """Replies (status packets) to one instruction."""
        p, code = ins.params, ins.instruction
        wide = self.protocol == 2.0
        if code == INSTRUCTIONS["SYNC_WRITE"]:
            if len(p) < (4 if wide else 2):
                return []
            addr = (p[0] | p[1] << 8) if wide else p[0]
            size = (p[2] | p[3] << 8) if wide else p[1]
            body = p[4:] if wide else p[2:]
            for k in range(0, len(body) - size, size + 1):
                s = self.servos.get(body[k])
                if s is not None and s.in_range(addr, size):
                    s.update()
                    s.write(addr, bytes(body[k + 1:k + 1 + size]))
            return []
        if code == INSTRUCTIONS["SYNC_READ"] and wide and ins.servo_id == BROADCAST_ID:
            if len(p) < 5:
                return []
            addr, size = p[0] | p[1] << 8, p[2] | p[3] << 8
            out = []
            for sid in p[4:]:
                s = self._answering(sid)
                if s is None:
                    continue
                if not s.in_range(addr, size):
                    out.append(self._status(sid, P2_ACCESS_ERROR))
                else:
                    out.append(self._status(sid, s.status_error(),
                                            bytes(s.memory[addr:addr + size])))
            return out
        if ins.servo_id == BROADCAST_ID:
            if code == INSTRUCTIONS["PING"] and wide:
                return [self._ping_reply(s) for sid, s in sorted(self.servos.items())
                        if self._answering(sid) is not None]
            return []
        s = self._answering(ins.servo_id)
        if s is None:
            return []
        sid = ins.servo_id
        if code == INSTRUCTIONS["PING"]:
            return [self._ping_reply(s)]
        if code == INSTRUCTIONS["READ"]:
            if len(p) != (4 if wide else 2):
                return [self._cmd_error(sid, s)]
            addr = (p[0] | p[1] << 8) if wide else p[0]
            size = (p[2] | p[3] << 8) if wide else p[1]
            if not s.in_range(addr, size):
                return [self._range_error(sid, s)]
            return [self._status(sid, s.status_error(), bytes(s.memory[addr:addr + size]))]
        if code == INSTRUCTIONS["WRITE"]:
            if len(p) < (3 if wide else 2):
                return [self._cmd_error(sid, s)]
            addr = (p[0] | p[1] << 8) if wide else p[0]
            data = bytes(p[2:] if wide else p[1:])
            if not s.in_range(addr, len(data)):
                return [self._range_error(sid, s)]
            s.write(addr, data)
            return [self._status(sid, s.status_error())]
        if code == INSTRUCTIONS["REBOOT"] and wide:
            s.set_hardware_error(0)
            return [self._status(sid, 0)]
        return [self._cmd_error(sid, s)]

    def _ping_reply(self, s: EmulatedServo) -> bytes:
        if self.protocol == 2.0:
            n = s.model_number
            return self._status(s.spec.servo_id, s.status_error(),
                                bytes([n & 0xFF, n >> 8, self.firmware_version]))
        return self._status(s.spec.servo_id, s.status_error())

    def _cmd_error(self, sid: int, s: EmulatedServo) -> bytes:
        if self.protocol == 2.0:
            return self._status(sid, P2_INSTRUCTION_ERROR | s.status_error())
        return self._status(sid, P1_INSTRUCTION_ERROR | s.status_error())

    def _range_error(self, sid: int, s: EmulatedServo) -> bytes:
        if self.protocol == 2.0:
            return self._status(sid, P2_ACCESS_ERROR | s.status_error())
        return self._status(sid, P1_RANGE_ERROR | s.status_error())

    # ------------------------------------------------------------------ test helpers
    def goal_positions(self) -> dict[int, int]:
        """Raw goal position of each servo."""
        with self.lock:
            return {sid: s.get(Register.GOAL_POSITION) for sid, s in self.servos.items()}

    def torque(self) -> dict[int, int]:
        """Torque Enable of each servo."""
        with self.lock:
            return {sid: s.get(Register.TORQUE_ENABLE) for sid, s in self.servos.items()}

    def set_hardware_error(self, sid: int, bits: int) -> None:
        """Flag a hardware fault on one servo (e.g. 0x20 overload)."""
        with self.lock:
            self.servos[sid].set_hardware_error(bits)

    def clear_trace(self) -> None:
        """Forget the byte trace."""
        with self.lock:
            self.trace.clear()


def default_servos(protocol: float, ids: tuple[int, ...] = (1, 2)) -> list[ServoSpec]:
    """Two fingers of the hand, XM430-W350 on 2.0 or MX-28 on 1.0, opposite load signs."""
    model = "XM430-W350" if protocol == 2.0 else "MX-28"
    return [ServoSpec(servo_id=i, model=model, position=1024, contact_position=1400,
                      stiffness=4.0, load_sign=1 if k % 2 == 0 else -1,
                      tendon_taut_position=1200, tendon_load=20.0)
            for k, i in enumerate(ids)]
