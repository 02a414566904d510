"""The Arduino sketch's line formats agree with the host parser (no AVR toolchain here)."""

from __future__ import annotations

import re
from pathlib import Path

from hapticpose.drivers.flx.protocol import FlxFrame, FlxStatus, checksum, parse_line

SKETCH = (Path(__file__).resolve().parents[2] / "hapticpose" / "drivers" / "firmware"
          / "flx_finger" / "flx_finger.ino").read_text()


def sketch_format(tag: str) -> str:
    m = re.search(r'"(' + tag + r',[^"]*)"', SKETCH)
    assert m, tag
    return m.group(1).replace("%lu", "%d").replace("%u", "%d")


def sketch_line(payload: str) -> bytes:
    # sendLine(): '$' + payload + '*' + "%02X" of the XOR + '\n'
    return b"$" + payload.encode() + b"*" + f"{checksum(payload.encode()):02X}".encode() + b"\n"


def test_sample_line_parses():
    line = sketch_line(sketch_format("FLX") % (65535, 4294967295, 1023, 0, 12, 1023))
    assert parse_line(line) == FlxFrame(65535, 4294967295, (1023, 0), (12, 1023))


def test_status_lines_parse():
    assert parse_line(sketch_line(sketch_format("FLXB") % (3, 4, 1))) == \
        FlxStatus("baseline", {"base1": 3, "base2": 4, "reason": 1})
    assert parse_line(sketch_line(sketch_format("FLXI") % (100, 100))).kind == "identity"


def test_rate_and_no_auto_zero():
    rate = int(re.search(r"RATE_HZ = (\d+);", SKETCH).group(1))
    assert rate >= 50
    setup = SKETCH[SKETCH.index("void setup()"):SKETCH.index("void loop()")]
    assert "zeroBaseline" not in setup  # zeroing happens only on the host's command
    assert "reportBaseline(0)" in setup  # ...and the boot baseline is reported
