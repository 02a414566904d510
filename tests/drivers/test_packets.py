"""Packet framing of the emulator against the ROBOTIS e-manual's published examples."""

from hypothesis import given
from hypothesis import strategies as st

from hapticpose.drivers.emulators.dynamixel_packets import (
    PacketParser,
    checksum1,
    crc16,
    p1_packet,
    p2_packet,
    p2_status,
    stuff,
    unstuff,
)


def test_p2_ping_and_status_match_the_e_manual():
    assert p2_packet(1, 0x01, b"") == bytes.fromhex("ff ff fd 00 01 03 00 01 19 4e")
    # status of an XM430-W210 (model 1030 = 0x0406, firmware 0x26)
    assert p2_status(1, 0, bytes([0x06, 0x04, 0x26])) == bytes.fromhex(
        "ff ff fd 00 01 07 00 55 00 06 04 26 65 5d")


def test_p1_ping_matches_the_e_manual():
    assert p1_packet(1, 0x01) == bytes.fromhex("ff ff 01 02 01 fb")
    assert checksum1(bytes([1, 2, 1])) == 0xFB


def test_crc_of_empty_and_known():
    assert crc16(b"") == 0
    assert crc16(bytes.fromhex("ff ff fd 00 01 03 00 01")) == 0x4E19


@given(st.binary(max_size=64))
def test_stuffing_round_trips_and_removes_headers(payload):
    s = stuff(payload)
    assert unstuff(s) == payload
    # after stuffing, no FF FF FD is followed by anything but the stuffed FD
    for i in range(len(s) - 3):
        if s[i:i + 3] == b"\xff\xff\xfd":
            assert s[i + 3] == 0xFD


def test_stuffed_packet_parses_back():
    pkt = p2_packet(3, 0x03, bytes([0x10, 0x00, 0xFF, 0xFF, 0xFD, 0x07]))
    assert b"\xff\xff\xfd\xfd" in pkt
    (ins,) = PacketParser(2.0).feed(pkt)
    assert ins.params == bytes([0x10, 0x00, 0xFF, 0xFF, 0xFD, 0x07])


@given(st.binary(max_size=40), st.integers(1, 20))
def test_parser_finds_packets_in_noise_split_anywhere(noise, cut):
    pkt = p2_packet(2, 0x02, bytes([0x84, 0x00, 0x04, 0x00]))
    stream = noise.replace(b"\xff", b"\x00") + pkt + pkt
    parser = PacketParser(2.0)
    got = parser.feed(stream[:cut]) + parser.feed(stream[cut:])
    assert [g.raw for g in got] == [pkt, pkt]


@given(st.binary(max_size=200))
def test_parser_never_raises_on_garbage(data):
    for proto in (1.0, 2.0):
        PacketParser(proto).feed(data)
