"""Every supported Dynamixel model: tables as data, per-model load units, byte-level probes of
new models through the real dynamixel_sdk, unknown models, the retry helper, physical thresholds."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.drivers.base import EpisodeEnded
from hapticpose.drivers.dynamixel.bus import BusConfig, DynamixelBus
from hapticpose.drivers.dynamixel.errors import BusConfigError, ServoCommError
from hapticpose.drivers.dynamixel.tables import (
    MODELS,
    MODELS_BY_NAME,
    LoadKind,
    LoadUnitError,
    Register,
)
from hapticpose.drivers.emulators import DynamixelEmulator, ServoSpec
from hapticpose.drivers.emulators.dynamixel_packets import p2_packet, p2_status
from hapticpose.drivers.flx.reader import FlxConfig
from hapticpose.drivers.hand_config import FingerConfig, HandConfig, HandConfigError
from hapticpose.drivers.hardware_hand import HardwareHand

#: The X series and MX(2.0) models the issue lists, each with its e-Manual model number.
X_AND_MX2 = {
    "XL330-M077": 1190, "XL330-M288": 1200, "XL430-W250": 1060, "2XL430-W250": 1090,
    "XC430-W150": 1070, "XC430-W240": 1080, "2XC430-W250": 1160, "XM430-W210": 1030,
    "XM430-W350": 1020, "XH430-W210": 1010, "XH430-W350": 1000, "XH430-V210": 1050,
    "XH430-V350": 1040, "XD430-T210": 1011, "XD430-T350": 1001, "XM540-W150": 1130,
    "XM540-W270": 1120, "XH540-W150": 1110, "XH540-W270": 1100, "XH540-V150": 1150,
    "XH540-V270": 1140, "XW430-T200": 1280, "XW430-T333": 1270, "XW540-T140": 1180,
    "XW540-T260": 1170, "MX-28(2.0)": 30, "MX-64(2.0)": 311, "MX-106(2.0)": 321,
}
PRESENT_LOAD_MODELS = {"XL430-W250", "2XL430-W250", "XC430-W150", "XC430-W240", "2XC430-W250",
                       "MX-28(2.0)"}


def test_every_listed_model_is_supported_with_its_number():
    for name, number in X_AND_MX2.items():
        assert MODELS_BY_NAME[name].model_number == number, name
        assert MODELS[number].name == name
    assert {"MX-28", "MX-64", "MX-106", "RX-28", "RX-64", "AX-12A"} <= set(MODELS_BY_NAME)
    assert len(MODELS) == len(MODELS_BY_NAME)  # numbers and names both unique


@pytest.mark.parametrize("name", sorted(MODELS_BY_NAME))
def test_table_is_self_consistent(name):
    t = MODELS_BY_NAME[name]
    start, size = t.state_block
    for reg in (Register.PRESENT_POSITION, Register.PRESENT_LOAD):
        a, n = t.address(reg)
        assert start <= a and a + n <= start + size, "one read must cover position and load"
    want = LoadKind.LOAD if name in PRESENT_LOAD_MODELS or t.protocol == 1.0 else LoadKind.CURRENT
    assert t.load_kind is want
    # Only models that report current have a Current Limit (and it is EEPROM).
    assert (Register.CURRENT_LIMIT in t.registers) == (t.load_kind is LoadKind.CURRENT)
    assert (Register.CURRENT_LIMIT in t.eeprom) == (t.load_kind is LoadKind.CURRENT)
    if t.load_kind is LoadKind.LOAD:
        assert t.load_unit == 0.1


@pytest.mark.parametrize("name, counts, percent, ma", [
    ("XM430-W350", 100, 100 * 2.69 / 2300 * 100, 269.0),   # 2.69 mA per count, 2.3 A stall
    ("XL330-M288", 100, 100 * 1.0 / 1470 * 100, 100.0),    # 1 mA per count, 1.47 A stall
    ("XH430-V350", 100, 100 * 1.34 / 700 * 100, 134.0),    # 1.34 mA per count, 0.7 A stall
    ("MX-64(2.0)", -50, -50 * 3.36 / 4100 * 100, -168.0),  # 3.36 mA per count, signed
    ("XL430-W250", 100, 10.0, 130.0),                      # Present Load 0.1 %, 1.3 A stall
    ("XC430-W240", -250, -25.0, -350.0),                   # 1.4 A stall
    ("MX-28(2.0)", 30, 3.0, 42.0),                         # Present Load, 1.4 A stall
    ("MX-28", -30, -3.0, None),                            # 1.0: no stall current in table
])
def test_per_model_unit_conversion(name, counts, percent, ma):
    t = MODELS_BY_NAME[name]
    assert t.load_to(counts, "percent") == pytest.approx(percent, rel=1e-9)
    assert t.load_from(t.load_to(counts, "percent"), "percent") == pytest.approx(counts)
    if ma is None:
        with pytest.raises(LoadUnitError):
            t.load_to(counts, "mA")
    else:
        assert t.load_to(counts, "mA") == pytest.approx(ma, rel=1e-9)


def test_the_same_count_is_not_the_same_load_across_models():
    pct = {n: MODELS_BY_NAME[n].load_to(100, "percent") for n in
           ("XM430-W350", "XL330-M077", "XL430-W250", "MX-28")}
    assert len({round(v, 6) for v in pct.values()}) == 3  # XL430 and MX-28: both 0.1 %/count
    assert pct["XM430-W350"] == pytest.approx(11.7, abs=0.01)
    assert pct["XL330-M077"] == pytest.approx(6.80, abs=0.01)


@pytest.mark.parametrize("name, unit", [("XW430-T200", "percent"), ("XD430-T350", "percent"),
                                        ("MX-28", "mA"), ("AX-12A", "mA")])
def test_missing_stall_current_refuses_the_conversion(name, unit):
    with pytest.raises(LoadUnitError, match=f"{re.escape(name)}.*load_unit"):
        MODELS_BY_NAME[name].load_scale(unit)


# ---------------------------------------------------------------- new models on the wire
def _emulator(model: str, *, torque: bool = False, **spec) -> DynamixelEmulator:
    servos = [ServoSpec(servo_id=i, model=model, position=1500, contact_position=1400,
                        stiffness=2.0, load_sign=1 if i == 1 else -1, **spec) for i in (1, 2)]
    emu = DynamixelEmulator(2.0, servos)
    if torque:  # holding against the object: a non-zero signed load
        for s in emu.servos.values():
            s.write(s.table.address(Register.TORQUE_ENABLE)[0], b"\x01")
    return emu.start()


@pytest.mark.parametrize("model", ["XL430-W250", "XL330-M288", "XH540-V270", "MX-28(2.0)"])
def test_probe_new_models_byte_level(model, capsys):
    emu = _emulator(model, torque=True)
    try:
        rc = main(["hand", "probe", "--port", emu.path, "--protocol", "2", "--ids", "1,2",
                   "--latency-ms", "10", "--json"])
        out = json.loads(capsys.readouterr().out)
        sync = [b for d, b in emu.trace if d == "rx" and b[7] == 0x82]
        replies = [b for d, b in emu.trace if d == "tx"][-2:]
    finally:
        emu.stop()
    assert rc == 0
    t = MODELS_BY_NAME[model]
    # One SYNC_READ of Present Load/Current .. Present Position (126, 10 bytes) for both.
    assert sync[-1] == p2_packet(0xFE, 0x82, bytes([126, 0, 10, 0, 1, 2]))
    for s, reply, sign in zip(out["servos"], replies, (1, -1), strict=True):
        assert s["model_number"] == t.model_number and s["model"] == model
        assert s["load_kind"] == t.load_kind.value
        params = reply[9:-2]  # header 4, id, length 2, instruction, error | params | CRC 2
        assert reply == p2_status(s["id"], 0, params)
        counts = int.from_bytes(params[0:2], "little", signed=True)
        assert s["load"] == counts and sign * counts > 0  # pressed past contact, signed
        assert s["position"] == int.from_bytes(params[6:10], "little", signed=True)
        assert s["load_percent"] == pytest.approx(t.load_to(counts, "percent"), abs=1e-3) \
            if t.stall_current_ma or t.load_kind is LoadKind.LOAD else s["load_percent"] is None


def test_unknown_model_lists_supported_and_names_the_key(capsys):
    emu = _emulator("XM430-W350", model_number=4242)
    try:
        argv = ["hand", "probe", "--port", emu.path, "--ids", "1,2", "--latency-ms", "10",
                "--json"]
        rc = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(err) == 1, err
        assert "model number 4242" in err[0] and "XL430-W250 (1060)" in err[0]
        assert 'control_table = "XM430-W350"' in err[0] and "MX-28 (29)" not in err[0]
        rc = main(argv + ["--control-table", "XM430-W350"])
        out = json.loads(capsys.readouterr().out)
    finally:
        emu.stop()
    assert rc == 0
    assert [(s["model_number"], s["model"]) for s in out["servos"]] == [(4242, "XM430-W350")] * 2


def test_control_table_must_exist_and_match_the_protocol():
    with pytest.raises(BusConfigError, match="control_table 'XZ999' is not a supported model"):
        BusConfig(port="x", control_table="XZ999").validate()
    with pytest.raises(BusConfigError, match="Protocol 1 table"):
        BusConfig(port="x", protocol=2.0, control_table="MX-28").validate()


# ---------------------------------------------------------------- the one retry helper
@pytest.mark.parametrize("op", ["ping", "read", "write", "sync_read", "reboot"])
def test_every_transaction_retries_through_the_same_helper(op):
    emu = _emulator("XL430-W250")
    bus = DynamixelBus(BusConfig(port=emu.path, ids=(1, 2), latency_timer_ms=5.0, retries=2))
    try:
        bus.open()
        run = {"ping": lambda: bus.ping(1),
               "read": lambda: bus._read_bytes(1, 132, 4),
               "write": lambda: bus._write_bytes(1, 116, [0, 6, 0, 0]),
               "sync_read": lambda: bus.read_state(),
               "reboot": lambda: bus.reboot(1)}[op]
        before = bus.stats.retries, bus.stats.timeouts, bus.stats.transactions
        per_attempt = 2 if op == "sync_read" else 1  # a SYNC_READ gets one reply per servo
        emu.faults.drop_replies = 2 * per_attempt  # two lost attempts: the third one answers
        run()
        after = bus.stats.retries, bus.stats.timeouts, bus.stats.transactions
        assert [a - b for a, b in zip(after, before, strict=True)] == [2, 2, 3]
        emu.faults.drop_replies = 3 * per_attempt  # every attempt lost
        name = {"sync_read": "SYNC_READ", "read": "READ", "write": "WRITE"}.get(op, op.upper())
        with pytest.raises(ServoCommError, match=f"no reply to {name}.* after 3 attempts"):
            run()
    finally:
        emu.faults.drop_replies = 0
        bus.close()
        emu.stop()


# ---------------------------------------------------------------- physical thresholds
@pytest.fixture
def flx():
    from hapticpose.drivers.emulators import FlxEmulator

    emu = FlxEmulator(rate_hz=100.0, rng=np.random.default_rng(1)).start()
    yield emu
    emu.stop()


@pytest.mark.parametrize("model, unit, closing, overload, counts_per_unit", [
    ("XL430-W250", "percent", 10.0, 60.0, 10.0),    # Present Load: 10 counts per %
    ("XL330-M077", "mA", 100.0, 600.0, 1.0),        # Present Current: 1 count per mA
    ("XM430-W350", "mA", 269.0, 1614.0, 1 / 2.69),  # 2.69 mA per count
])
def test_overload_threshold_is_physical_per_model(model, unit, closing, overload,
                                                  counts_per_unit, flx, tmp_path):
    emu = DynamixelEmulator(2.0, [
        ServoSpec(servo_id=i, model=model, position=1024, contact_position=1400, stiffness=4.0,
                  load_sign=1 if i == 1 else -1, tendon_taut_position=1200, tendon_load=20.0)
        for i in (1, 2)]).start()
    cfg = HandConfig(bus=BusConfig(port=emu.path, protocol=2.0, latency_timer_ms=10.0),
                     fingers=(FingerConfig(1), FingerConfig(2)), flx=FlxConfig(port=flx.path),
                     control_period_s=0.02, load_unit=unit, closing_load=closing,
                     overload_limit=overload, taut_load=closing / 10,
                     session_dir=str(tmp_path / "s"))
    try:
        with HardwareHand(cfg) as hand:
            hand.open()
            assert hand.load_scales() == pytest.approx([1 / counts_per_unit] * 2)
            hand.grasp()
            assert (np.abs(hand.last.load_counts) >= closing * counts_per_unit - 1e-6).all()
            assert hand.last.load == pytest.approx(np.abs(hand.last.load_counts) / counts_per_unit)
            with pytest.raises(EpisodeEnded, match=f"overload stop.*{overload:g}") as exc:
                for _ in range(300):
                    hand.apply(np.array([0.02, 0.02]))
            assert exc.value.reason == "load"
            # Stopped exactly past the threshold converted for this model: counts above it.
            assert np.abs(hand.last.load_counts).max() > overload * counts_per_unit
    finally:
        emu.stop()


def test_a_unit_the_model_cannot_give_is_a_config_error(flx, tmp_path):
    emu = _emulator("XW430-T200")
    cfg = HandConfig(bus=BusConfig(port=emu.path, latency_timer_ms=10.0),
                     fingers=(FingerConfig(1), FingerConfig(2)), flx=FlxConfig(port=flx.path),
                     load_unit="percent", session_dir=str(tmp_path / "s"))
    try:
        with pytest.raises(HandConfigError, match='servo 1: XW430-T200 .*load_unit = "mA"'):
            with HardwareHand(cfg) as hand:
                hand.open()
    finally:
        emu.stop()


@pytest.mark.parametrize("model, unit", [("XL430-W250", "percent"), ("XL330-M077", "percent"),
                                         ("XW430-T333", "mA"), ("MX-28", "percent")])
def test_emulated_hand_toml_gives_physical_thresholds(tmp_path, model, unit):
    from hapticpose._cli.hardware import EmulateConfig, _write_hand_toml
    from hapticpose.drivers.hand_config import load_hand_config

    t = MODELS_BY_NAME[model]
    toml = tmp_path / "hand.toml"
    _write_hand_toml(EmulateConfig("hand", protocol=t.protocol, model=model,
                                   write_config=str(toml)), "/dev/null", "/dev/null")
    cfg = load_hand_config(toml)
    assert cfg.load_unit == unit
    assert t.load_from(cfg.closing_load, unit) == pytest.approx(100, abs=0.05)
    assert t.load_from(cfg.overload_limit, unit) == pytest.approx(600, abs=0.05)


def test_probe_text_output_names_model_and_units(capsys):
    emu = _emulator("XL430-W250", torque=True)
    try:
        rc = main(["hand", "probe", "--port", emu.path, "--ids", "1,2", "--latency-ms", "10"])
        out = capsys.readouterr().out.splitlines()
    finally:
        emu.stop()
    assert rc == 0
    assert re.match(r"servo 1: XL430-W250 \(model number 1060\), position \d+, load \d+ counts "
                    r"\([0-9.]+ % of stall torque, [0-9.]+ mA\)", out[0]), out


def test_docs_list_every_model_with_its_number():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "hardware.md").read_text()
    for t in MODELS.values():
        assert f"| {t.name} | {t.model_number} |" in text, t.name


def test_rig_control_table_drives_an_unknown_model(flx, tmp_path):
    from hapticpose.drivers.hand_config import hand_config_from_dict

    emu = _emulator("XL430-W250", model_number=4343)
    doc = {"load_unit": "percent", "closing_load": 5.0, "overload_limit": 60.0,
           "bus": {"port": emu.path, "ids": [1, 2], "latency_timer_ms": 10.0},
           "flx": {"port": flx.path}, "fingers": [{"servo_id": 1}, {"servo_id": 2}],
           "session_dir": str(tmp_path / "s")}
    try:
        with pytest.raises(BusConfigError, match=r"model number 4343.*\[bus\] table, e\.g\. "
                                                 r"control_table ="):
            with HardwareHand(hand_config_from_dict(doc, "rig.toml")) as hand:
                hand.open()
        doc["bus"]["control_table"] = "XL430-W250"
        with HardwareHand(hand_config_from_dict(doc, "rig.toml")) as hand:
            hand.open()
            assert hand.bus.reported_models == {1: 4343, 2: 4343}
            assert hand.load_scales() == pytest.approx([0.1, 0.1])  # XL430: 0.1 % per count
    finally:
        emu.stop()
