r"""The FlX-finger line protocol (firmware ``flx_finger.ino``): framed, checksummed ASCII lines.

Device → host, one line per sample (NMEA-style framing, XOR checksum of the bytes between
``$`` and ``*`` as two upper-case hex digits)::

    $FLX,<seq>,<t_ms>,<raw1>,<raw2>,<base1>,<base2>*<CS>\n     a sample of both FSRs
    $FLXB,<base1>,<base2>,<reason>*<CS>\n                      baseline report (boot/zero/query)
    $FLXI,<firmware>,<rate_hz>*<CS>\n                          identity, sent at boot

Host → device, one byte + newline: ``Z`` zero the baseline now, ``B`` report the baseline,
``I`` report identity. The firmware never zeroes on its own (the original zeroed 5 s after boot,
when the port opening had reset the Arduino with a finger possibly in contact).
"""

from __future__ import annotations

from dataclasses import dataclass

from hapticpose.errors import HapticposeError


class FlxError(HapticposeError):
    """Base of FlX-finger sensor errors."""


class FlxFrameError(FlxError, ValueError):
    """A line that is not a valid frame (bad framing, checksum, field count or range)."""


#: Host commands (bytes sent to the Arduino).
COMMANDS: dict[str, bytes] = {"zero": b"Z\n", "baseline": b"B\n", "identify": b"I\n"}

#: Field layout of each line kind: (name, min, max) integers, in order.
FRAME_FIELDS: dict[str, tuple[tuple[str, int, int], ...]] = {
    "FLX": (("seq", 0, 65535), ("t_ms", 0, 2**32 - 1), ("raw1", 0, 1023), ("raw2", 0, 1023),
            ("base1", 0, 1023), ("base2", 0, 1023)),
    "FLXB": (("base1", 0, 1023), ("base2", 0, 1023), ("reason", 0, 2)),
    "FLXI": (("firmware", 0, 65535), ("rate_hz", 1, 10000)),
}
#: Reasons of a baseline report (the ``reason`` field of ``FLXB``).
BASELINE_REASONS = ("boot", "zero", "query")
MAX_LINE_BYTES = 96


@dataclass(frozen=True)
class FlxFrame:
    """One sample of both FSRs.

    Attributes:
        seq: wrapping 16-bit sample counter (gaps reveal lost lines).
        t_ms: device clock, ms since boot (wraps at 2**32).
        raw: (raw1, raw2) 10-bit ADC counts.
        baseline: (base1, base2) the device's current zero.
    """

    seq: int
    t_ms: int
    raw: tuple[int, int]
    baseline: tuple[int, int]

    @property
    def counts(self) -> tuple[int, int]:
        """ADC counts relative to the device's baseline."""
        return (self.raw[0] - self.baseline[0], self.raw[1] - self.baseline[1])


@dataclass(frozen=True)
class FlxStatus:
    """A non-sample line: ``kind`` ``baseline`` or ``identity`` and its integer fields."""

    kind: str
    values: dict[str, int]


def checksum(payload: bytes) -> int:
    """XOR of the bytes between ``$`` and ``*``."""
    c = 0
    for b in payload:
        c ^= b
    return c


def _encode(tag: str, values: tuple[int, ...]) -> bytes:
    fields = FRAME_FIELDS[tag]
    if len(values) != len(fields):
        raise ValueError(f"{tag} takes {len(fields)} fields, got {len(values)}")
    for (name, lo, hi), v in zip(fields, values, strict=True):
        if not lo <= int(v) <= hi:
            raise ValueError(f"{tag}.{name}={v} outside {lo}..{hi}")
    payload = ",".join([tag, *(str(int(v)) for v in values)]).encode("ascii")
    return b"$" + payload + b"*" + f"{checksum(payload):02X}".encode("ascii") + b"\n"


def encode_frame(frame: FlxFrame) -> bytes:
    """The line the firmware sends for ``frame``."""
    return _encode("FLX", (frame.seq, frame.t_ms, *frame.raw, *frame.baseline))


def encode_status(status: FlxStatus) -> bytes:
    """The line the firmware sends for a baseline or identity report."""
    tag = {"baseline": "FLXB", "identity": "FLXI"}[status.kind]
    return _encode(tag, tuple(status.values[n] for n, _, _ in FRAME_FIELDS[tag]))


def parse_line(line: bytes) -> FlxFrame | FlxStatus:
    """Parse one line (with or without its trailing newline).

    Raises:
        FlxFrameError: anything but a well-formed line with a matching checksum.
    """
    if not isinstance(line, (bytes, bytearray)):
        raise FlxFrameError(f"expected bytes, got {type(line).__name__}")
    line = bytes(line).rstrip(b"\r\n")
    if len(line) > MAX_LINE_BYTES:
        raise FlxFrameError(f"line of {len(line)} bytes is longer than {MAX_LINE_BYTES}")
    if not line.startswith(b"$") or len(line) < 4 or line[-3:-2] != b"*":
        raise FlxFrameError(f"bad framing: {line[:40]!r}")
    payload, cs_text = line[1:-3], line[-2:]
    try:
        cs = int(cs_text.decode("ascii"), 16)
    except (UnicodeDecodeError, ValueError):
        raise FlxFrameError(f"bad checksum digits {cs_text!r}") from None
    if not all(c in b"0123456789ABCDEF" for c in cs_text):
        raise FlxFrameError(f"bad checksum digits {cs_text!r}")
    if checksum(payload) != cs:
        raise FlxFrameError(f"checksum mismatch: line says {cs:02X}, payload gives "
                            f"{checksum(payload):02X}")
    parts = payload.split(b",")
    try:
        tag = parts[0].decode("ascii")
    except UnicodeDecodeError:
        raise FlxFrameError(f"bad tag {parts[0]!r}") from None
    fields = FRAME_FIELDS.get(tag)
    if fields is None:
        raise FlxFrameError(f"unknown line kind {tag!r}")
    if len(parts) - 1 != len(fields):
        raise FlxFrameError(f"{tag} needs {len(fields)} fields, got {len(parts) - 1}")
    values = {}
    for (name, lo, hi), text in zip(fields, parts[1:], strict=True):
        if not text.isdigit() or len(text) > 10:
            raise FlxFrameError(f"{tag}.{name} is not a non-negative integer: {text[:12]!r}")
        v = int(text)
        if not lo <= v <= hi:
            raise FlxFrameError(f"{tag}.{name}={v} outside {lo}..{hi}")
        values[name] = v
    if tag == "FLX":
        return FlxFrame(values["seq"], values["t_ms"], (values["raw1"], values["raw2"]),
                        (values["base1"], values["base2"]))
    return FlxStatus("baseline" if tag == "FLXB" else "identity", values)
