"""Dynamixel Protocol 1.0 / 2.0 packet framing, written from the ROBOTIS e-manual, not the SDK.

Pure functions, so the emulator checks the SDK byte for byte instead of agreeing with itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

P1_HEADER = b"\xff\xff"
P2_HEADER = b"\xff\xff\xfd\x00"
STATUS_INSTRUCTION = 0x55

#: Instruction numbers, shared by both protocols (SYNC_READ and REBOOT are 2.0 only).
INSTRUCTIONS: dict[str, int] = {
    "PING": 0x01, "READ": 0x02, "WRITE": 0x03, "REBOOT": 0x08,
    "SYNC_READ": 0x82, "SYNC_WRITE": 0x83,
}
BROADCAST_ID = 0xFE


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16/BUYPASS (polynomial 0x8005, init 0), as Protocol 2.0 uses."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def checksum1(body: bytes) -> int:
    """Protocol 1.0 checksum of ID..last parameter: ``~sum & 0xFF``."""
    return (~sum(body)) & 0xFF


def stuff(payload: bytes) -> bytes:
    """Protocol 2.0 byte stuffing: insert 0xFD after every FF FF FD in the payload."""
    out = bytearray()
    for b in payload:
        out.append(b)
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes) -> bytes:
    """Inverse of `stuff`: drop the 0xFD that follows every FF FF FD."""
    out = bytearray()
    i = 0
    while i < len(payload):
        out.append(payload[i])
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd" and i + 1 < len(payload) \
                and payload[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def p2_packet(servo_id: int, instruction: int, params: bytes) -> bytes:
    """A Protocol 2.0 packet (instruction or status): header, stuffed body, CRC."""
    body = stuff(bytes([instruction]) + params)
    length = len(body) + 2
    head = P2_HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def p2_status(servo_id: int, error: int, params: bytes = b"") -> bytes:
    """A Protocol 2.0 status packet."""
    return p2_packet(servo_id, STATUS_INSTRUCTION, bytes([error]) + params)


def p1_packet(servo_id: int, instruction_or_error: int, params: bytes = b"") -> bytes:
    """A Protocol 1.0 packet; a status packet carries the error byte where the instruction goes."""
    body = bytes([servo_id, len(params) + 2, instruction_or_error]) + params
    return P1_HEADER + body + bytes([checksum1(body)])


@dataclass(frozen=True)
class Instruction:
    """One decoded instruction packet.

    Attributes:
        servo_id: target ID (0xFE broadcast).
        instruction: instruction number.
        params: unstuffed parameters.
        raw: the packet's bytes as they arrived.
    """

    servo_id: int
    instruction: int
    params: bytes
    raw: bytes


class PacketParser:
    """Incremental parser of instruction packets from a byte stream.

    Bytes that do not start a valid packet are skipped one at a time (counted in ``skipped``);
    packets with a bad CRC or checksum are dropped (counted in ``bad_checksum``).

    Args:
        protocol: 1.0 or 2.0.
    """

    def __init__(self, protocol: float):
        if protocol not in (1.0, 2.0):
            raise ValueError(f"protocol must be 1.0 or 2.0, got {protocol}")
        self.protocol = protocol
        self.buffer = bytearray()
        self.skipped = 0
        self.bad_checksum = 0

    def feed(self, data: bytes) -> list[Instruction]:
        """Add bytes; return every complete packet now available."""
        self.buffer += data
        out = []
        while True:
            pkt = self._next()
            if pkt is None:
                return out
            out.append(pkt)

    def _drop(self, n: int = 1) -> None:
        del self.buffer[:n]
        self.skipped += n

    def _next(self) -> Instruction | None:
        buf = self.buffer
        framing = _P2 if self.protocol == 2.0 else _P1
        while buf:
            idx = buf.find(framing.header)
            if idx < 0:
                # Keep a possible partial header at the end.
                keep = len(framing.header) - 1
                if len(buf) > keep:
                    self._drop(len(buf) - keep)
                return None
            if idx:
                self._drop(idx)
            total = framing.total(buf)
            if total is None or len(buf) < total:
                return None                         # wait for the rest of the packet
            if total == 0:                          # not a packet start: skip one byte
                self._drop()
                continue
            raw = bytes(buf[:total])
            if not framing.valid(raw):
                self.bad_checksum += 1
                self._drop()
                continue
            del buf[:total]
            return framing.decode(raw)
        return None


def _p2_total(buf: bytearray) -> int | None:
    if len(buf) < 7:
        return None
    length = buf[5] | (buf[6] << 8)
    return 0 if length < 3 or length > 1024 else 7 + length


def _p2_decode(raw: bytes) -> Instruction:
    body = unstuff(raw[7:-2])
    return Instruction(raw[4], body[0], body[1:], raw)


def _p1_total(buf: bytearray) -> int | None:
    if len(buf) < 4:
        return None
    # FF FF FF: the first FF is noise; a length below 2 cannot hold instruction and checksum
    return 0 if buf[2] == 0xFF or buf[3] < 2 else 4 + buf[3]


class _Framing(NamedTuple):
    """How one protocol frames a packet: its header, its total length, its check, its fields.

    The total length comes from the first bytes (``None``: not known yet, 0: these bytes cannot
    start a packet).
    """

    header: bytes
    total: Callable[[bytearray], int | None]
    valid: Callable[[bytes], bool]
    decode: Callable[[bytes], Instruction]


_P2 = _Framing(P2_HEADER, _p2_total, lambda raw: crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8)),
               _p2_decode)
_P1 = _Framing(P1_HEADER, _p1_total, lambda raw: checksum1(raw[2:-1]) == raw[-1],
               lambda raw: Instruction(raw[2], raw[4], raw[5:-1], raw))
