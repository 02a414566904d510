"""`HardwareHand` over both emulators: config, calibration, grasp, bounded steps, overload stop."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from hapticpose.drivers.base import EpisodeEnded
from hapticpose.drivers.dynamixel.bus import BusConfig
from hapticpose.drivers.dynamixel.tables import MODELS_BY_NAME
from hapticpose.drivers.flx.reader import FlxConfig
from hapticpose.drivers.hand_config import (
    FingerConfig,
    HandConfig,
    HandConfigError,
    HandError,
    hand_config_from_dict,
    load_hand_config,
)
from hapticpose.drivers.hardware_hand import HardwareHand, normalise_position, raw_position

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "hand.toml"


def pct(dxl, counts: float) -> float:
    """``counts`` load counts of the emulated servos' model in percent of its stall torque."""
    return MODELS_BY_NAME[dxl.servos[1].spec.model].load_to(counts, "percent")


def hand_config(dxl, flx, tmp_path, **kw) -> HandConfig:
    # The emulated contact model closes to about 100 counts; the thresholds are physical.
    base = dict(bus=BusConfig(port=dxl.path, protocol=dxl.protocol, latency_timer_ms=10.0),
                fingers=(FingerConfig(1), FingerConfig(2)),
                flx=FlxConfig(port=flx.path), control_period_s=0.02, load_unit="percent",
                closing_load=pct(dxl, 100), overload_limit=pct(dxl, 600),
                taut_load=pct(dxl, 10), session_dir=str(tmp_path / "session"))
    base.update(kw)
    return HandConfig(**base)


def wait_goals(dxl, want, timeout_s=1.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if dxl.goal_positions() == want:
            return True
        time.sleep(0.005)
    return dxl.goal_positions() == want


def test_example_config_loads():
    cfg = load_hand_config(EXAMPLE)
    assert cfg.bus.protocol == 2.0 and cfg.bus.ids == (1, 2)
    assert cfg.fingers[1].load_sign == 1 and cfg.flx.baudrate == 115200


@pytest.mark.parametrize("patch, msg", [
    ({"bus": {"port": "x", "protocol": 3}}, "protocol must be 1 or 2"),
    ({"colour": "red"}, "unknown key.*colour"),
    ({"bus": {"port": "x", "ids": [1, 3]}}, "bus.ids"),
    ({"closing_load": 900}, "closing_load"),
])
def test_bad_configs(patch, msg):
    data = {"load_unit": "percent", "bus": {"port": "x", "ids": [1, 2]},
            "fingers": [{"servo_id": 1}, {"servo_id": 2}], **patch}
    with pytest.raises(HandConfigError, match=msg):
        hand_config_from_dict(data)


def test_missing_config_file(tmp_path):
    with pytest.raises(HandConfigError, match="no such hand config"):
        load_hand_config(tmp_path / "nope.toml")


def test_position_maps_invert():
    pmax, d = np.array([4095.0, 1023.0]), np.array([1, -1])
    raw = np.array([1000, 300])
    assert (raw_position(normalise_position(raw, pmax, d), pmax, d) == raw).all()


def test_calibrate_grasp_steps_and_overload_stop(dxl, flx, tmp_path):
    cfg = hand_config(dxl, flx, tmp_path)
    with HardwareHand(cfg) as hand:
        hand.open()
        offsets = hand.calibrate_offsets()
        # The emulated tendons go taut at raw 1200 (of 4095 or 1023 full scale).
        pmax = hand.bus.tables[1].position_max
        assert offsets == pytest.approx([1200 / pmax] * 2, abs=0.01)
        stored = json.loads((tmp_path / "session" / "session.json").read_text())
        assert stored["motor_offsets"] == pytest.approx(offsets.tolist())

        s = hand.grasp()
        assert (hand.last.load >= cfg.closing_load).all()
        assert np.abs(s.load) == pytest.approx(hand.last.load / hand.load_scales())
        assert s.load[0] > 0 > s.load[1]  # mirrored servos: opposite signs, as published
        assert s.force == pytest.approx([0, 0], abs=3)  # relative to the episode start

        before = hand.setpoint.copy()
        s2 = hand.apply(np.array([0.5, -0.5]))  # clipped to the hand's bounds
        assert hand.setpoint - before == pytest.approx([0.02, -0.015])
        assert s2.time > s.time
        goals = raw_position(hand.setpoint, np.full(2, pmax), np.ones(2))
        assert wait_goals(dxl, {1: int(goals[0]), 2: int(goals[1])})

        with pytest.raises(EpisodeEnded) as exc:
            for _ in range(200):
                hand.apply(np.array([0.02, 0.02]))
        assert exc.value.reason == "load" and hand.end_reason == "load"
        release = raw_position(offsets, np.full(2, pmax), np.ones(2))
        assert wait_goals(dxl, {1: int(release[0]), 2: int(release[1])}), \
            "overload stop must release both tendons"
        with pytest.raises(EpisodeEnded):
            hand.apply(np.zeros(2))


def test_servo_overload_bit_releases_tendons(dxl, flx, tmp_path):
    cfg = hand_config(dxl, flx, tmp_path)
    with HardwareHand(cfg) as hand:
        hand.open()
        hand.grasp()
        dxl.set_hardware_error(1, 0x20)
        with pytest.raises(EpisodeEnded, match="servo 1.*overload") as exc:
            hand.apply(np.zeros(2))
        assert exc.value.reason == "load" and hand.overload_stops == 1
        pmax = hand.bus.tables[1].position_max
        release = raw_position(hand.offsets, np.full(2, pmax), np.ones(2))
        assert wait_goals(dxl, {1: int(release[0]), 2: int(release[1])})


def test_session_calibration_is_reused(dxl, flx, tmp_path):
    cfg = hand_config(dxl, flx, tmp_path)
    with HardwareHand(cfg) as hand:
        hand.open()
        first = hand.calibrate_offsets()
    with HardwareHand(cfg) as hand:
        hand.open()
        assert hand.offsets == pytest.approx(first)


def test_grasp_without_object_fails_clearly(dxl, flx, tmp_path):
    for s in dxl.servos.values():
        s.spec.contact_position = None
    cfg = hand_config(dxl, flx, tmp_path, grasp_timeout_s=0.5, motor_offsets=(0.3, 0.3))
    with HardwareHand(cfg) as hand:
        hand.open()
        with pytest.raises(HandError, match=r"closing load [0-9.]+% not reached"):
            hand.grasp()


def test_stale_sensor_is_an_error_not_an_old_value(dxl, flx, tmp_path):
    from hapticpose.drivers.flx.reader import FlxStaleError

    cfg = hand_config(dxl, flx, tmp_path)
    cfg.flx = FlxConfig(port=flx.path, max_age_s=0.05)
    with HardwareHand(cfg) as hand:
        hand.open()
        hand.grasp()
        flx.faults.stall = True
        time.sleep(0.1)
        with pytest.raises(FlxStaleError):
            hand.apply(np.zeros(2))


def test_closed_loop_haptic_servo(dxl, flx, tmp_path):
    """A few steps of the HS controller on HardwareHand; the emulator sees every goal."""
    from hapticpose.control.haptic_servo import HapticServo, ServoConfig

    cfg = hand_config(dxl, flx, tmp_path, overload_limit=pct(dxl, 5000))
    # A fixed geometric stand-in for the estimator: the object sits between the fingertips,
    # x from the difference of the two actuator angles, y from their mean.
    geometry = np.array([[100.0, -100.0], [50.0, 50.0]])
    ctrl = HapticServo(ServoConfig(), HardwareHand.action_low, HardwareHand.action_high)
    ctrl.reset(np.array([3.0, 40.0]))
    with HardwareHand(cfg) as hand:
        hand.open()
        s = hand.grasp()
        q0 = s.q.copy()
        pmax = hand.bus.tables[1].position_max
        for _ in range(8):
            mean = np.r_[geometry @ (s.q - q0) + np.array([0.0, 30.0]), 0.0]
            a = ctrl.act(s.features, mean, np.eye(3))
            s = hand.apply(a)
            goals = raw_position(hand.setpoint, np.full(2, pmax), np.ones(2))
            assert wait_goals(dxl, {1: int(goals[0]), 2: int(goals[1])})
        # The loop drove the estimate towards the goal.
        final = geometry @ (s.q - q0) + np.array([0.0, 30.0])
        assert np.hypot(*(final - [3.0, 40.0])) < np.hypot(*([0.0, 30.0] - np.array([3.0, 40.0])))


def test_servo_lost_mid_recording_keeps_the_journal_for_recovery(dxl, flx, tmp_path):
    from hapticpose.data import EpisodeStore
    from hapticpose.drivers.dynamixel.errors import ServoCommError
    from hapticpose.drivers.recorder import EpisodeRecorder, random_policy, record_episode

    cfg = hand_config(dxl, flx, tmp_path)
    cfg.bus.retries = 1
    rec = EpisodeRecorder(tmp_path / "store", fsync=False)

    def pull_servo_2(k):
        if k == 4:
            dxl.faults.silent_ids = {2}

    with HardwareHand(cfg) as hand:
        hand.open()
        with pytest.raises(ServoCommError, match="servo 2"):
            record_episode(hand, rec, "ep0", "cyl30",
                           random_policy(hand.action_low, hand.action_high),
                           np.random.default_rng(0), 50, on_step=pull_servo_2)
        dxl.faults.silent_ids = set()
    assert len(rec.leftover_journals()) == 1
    (ep,) = rec.recover()
    assert len(ep) == 5 and ep.end_reason == "unknown"
    assert ep.settings["closing_load"] == 100.0
    assert len(EpisodeStore(tmp_path / "store").load()) == 1


def test_flx_reference_calibration_is_stored_with_the_session(dxl, flx, tmp_path):
    cfg = hand_config(dxl, flx, tmp_path)
    with HardwareHand(cfg) as hand:
        hand.open()
        hand.calibrate_offsets()
        hand.flx.zero()
        flx.force_counts[:] = [70, 90]  # the 100 g reference on both pads
        time.sleep(0.05)
        cal = hand.calibrate_flx_reference(duration_s=0.2)
        flx.force_counts[:] = 0
        assert cal.v_o == pytest.approx((70, 90), abs=2)
    stored = json.loads((tmp_path / "session" / "session.json").read_text())
    assert stored["flx_v_o"] == pytest.approx(list(cal.v_o)) and "motor_offsets" in stored
    with HardwareHand(cfg) as hand:
        hand.open()
        assert hand.settings["flx_v_o_2"] == pytest.approx(cal.v_o[1])
