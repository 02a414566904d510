"""FlX-finger line protocol (fuzzed) and the pyserial reader against the pty emulator."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hapticpose.drivers.flx.protocol import (
    FlxFrame,
    FlxFrameError,
    FlxStatus,
    encode_frame,
    encode_status,
    parse_line,
)
from hapticpose.drivers.flx.reader import (
    FlxConfig,
    FlxError,
    FlxReader,
    FlxStaleError,
    reference_calibration,
)

frames = st.builds(FlxFrame, st.integers(0, 65535), st.integers(0, 2**32 - 1),
                   st.tuples(st.integers(0, 1023), st.integers(0, 1023)),
                   st.tuples(st.integers(0, 1023), st.integers(0, 1023)))


def wait_until(pred, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_known_line():
    line = encode_frame(FlxFrame(7, 1234, (512, 100), (500, 90)))
    assert line == b"$FLX,7,1234,512,100,500,90*" + line[-3:-1] + b"\n"
    assert parse_line(line).counts == (12, 10)


@given(frames)
def test_frame_round_trip(frame):
    assert parse_line(encode_frame(frame)) == frame


def test_status_round_trip():
    s = FlxStatus("baseline", {"base1": 3, "base2": 4, "reason": 1})
    assert parse_line(encode_status(s)) == s


@given(st.binary(max_size=120))
def test_parser_fuzz_only_frame_errors(data):
    try:
        item = parse_line(data)
    except FlxFrameError:
        return
    assert isinstance(item, (FlxFrame, FlxStatus))


@given(frames, st.integers(1, 40), st.integers(1, 255))
def test_any_single_byte_corruption_is_caught(frame, pos, mask):
    line = bytearray(encode_frame(frame))
    pos = pos % (len(line) - 1)  # not the newline
    line[pos] ^= mask
    try:
        got = parse_line(bytes(line))
    except FlxFrameError:
        return
    # A flip that survives must leave the frame intact (e.g. hex case in the checksum is refused).
    assert got == frame


def test_reader_stream_zero_and_counts(flx):
    with FlxReader(FlxConfig(port=flx.path)) as r:
        r.wait_for_sample()
        base = r.zero()
        assert base == flx.baseline
        flx.force_counts[:] = [40, 25]
        assert wait_until(lambda: r.latest().frame.baseline == base
                          and r.latest().frame.counts[0] > 30)
        c = r.latest().frame.counts
        assert abs(c[0] - 40) <= 3 and abs(c[1] - 25) <= 3
        assert r.stats.bad_frames == 0


def test_bad_checksums_dropped_and_counted(flx):
    with FlxReader(FlxConfig(port=flx.path)) as r:
        r.wait_for_sample()
        flx.faults.corrupt_lines = 5
        flx.faults.garbage = b"\x00\xffnoise$FLX,1,2*ZZ\n"
        assert wait_until(lambda: r.stats.bad_frames >= 6)
        assert wait_until(lambda: r.stats.lost_frames >= 5)
        assert r.stats.bad_frames == 6  # the sequence numbers reveal the dropped lines
        r.latest()


def test_sequence_gap_counted(flx):
    with FlxReader(FlxConfig(port=flx.path)) as r:
        r.wait_for_sample()
        flx.faults.skip_lines = 3
        assert wait_until(lambda: r.stats.lost_frames >= 3)
        assert r.stats.sequence_gaps == 1 and r.stats.lost_frames == 3


def test_cable_pull_stale_then_reconnect(flx):
    cfg = FlxConfig(port=flx.path, max_age_s=0.1, reconnect_interval_s=0.05)
    with FlxReader(cfg) as r:
        r.wait_for_sample()
        flx.disconnect()
        assert wait_until(lambda: r.stats.disconnects == 1)
        time.sleep(0.15)
        with pytest.raises(FlxStaleError, match="old"):
            r.latest()
        flx.reconnect()
        assert wait_until(lambda: r.stats.reconnects == 1)
        r.wait_for_sample(timeout_s=1.0)
        assert r.latest().frame.seq < 50  # the Arduino rebooted: a fresh stream


def test_stalled_sensor_is_stale_not_old_value(flx):
    with FlxReader(FlxConfig(port=flx.path, max_age_s=0.08)) as r:
        r.wait_for_sample()
        flx.faults.stall = True
        time.sleep(0.15)
        with pytest.raises(FlxStaleError):
            r.latest()


def test_zero_without_confirmation_times_out(flx):
    with FlxReader(FlxConfig(port=flx.path, command_timeout_s=0.1)) as r:
        r.wait_for_sample()
        flx.disconnect()
        with pytest.raises(FlxError):
            r.zero()


def test_missing_port():
    from hapticpose.drivers.flx.reader import FlxPortError

    with pytest.raises(FlxPortError, match="/nonexistent/flx"):
        FlxReader(FlxConfig(port="/nonexistent/flx")).start()


def test_reference_calibration(flx):
    with FlxReader(FlxConfig(port=flx.path)) as r:
        r.wait_for_sample()
        r.zero()
        flx.force_counts[:] = [80, 60]
        time.sleep(0.05)
        cal = r.calibrate_reference(duration_s=0.2)
    assert cal.v_o == pytest.approx((80, 60), abs=2)
    assert cal.to_grams(np.array([[40.0, 60.0]]))[0] == pytest.approx([50, 100], rel=0.05)


def test_reference_calibration_refuses_unloaded_pad():
    with pytest.raises(FlxError, match="pad 2"):
        reference_calibration(np.array([[50.0, 1.0], [52.0, 0.0]]))
