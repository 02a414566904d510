"""`HardwareHand`: the real two-finger hand (Dynamixel servos + FlX-finger Arduino) as a `Hand`.

Features come out in the published data's units: q = normalised servo position (raw / full
scale, absolute), L = signed servo load counts × the finger's sign, F = FlX counts relative
to the episode start. Thresholds (closing, overload, taut, drop) are physical: percent of the
servo's stall torque or mA, as ``load_unit`` says, converted per model with its control table
(one load count is 2.69 mA on an XM430, 1 mA on an XL330, 0.1 % of max torque on an XL430).
Each session calibrates the actuator zero offsets (where each tendon becomes taut) and stores
them in the session directory, because sessions differ (the published data has offsets
0.12/0.18, 0.12/0.32 and 0.01/0.33). Its config is `hapticpose.drivers.hand_config.HandConfig`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.store import atomic_write_json
from hapticpose.drivers.base import EpisodeEnded, Hand, HapticSample
from hapticpose.drivers.dynamixel.bus import DynamixelBus, ServoState
from hapticpose.drivers.dynamixel.errors import DynamixelError, ServoHardwareError
from hapticpose.drivers.dynamixel.tables import LoadUnit, LoadUnitError
from hapticpose.drivers.flx.protocol import FlxError
from hapticpose.drivers.flx.reader import FlxCalibration, FlxReader
from hapticpose.drivers.hand_config import HandConfig, HandConfigError, HandError
from hapticpose.errors import HapticposeError


def normalise_position(raw: np.ndarray, position_max: np.ndarray, direction: np.ndarray
                       ) -> np.ndarray:
    """(2,) raw positions → normalised [0, 1] closing positions."""
    raw = np.asarray(raw, dtype=np.float64)
    q = raw / position_max
    return np.where(direction > 0, q, 1.0 - q)


def raw_position(q: np.ndarray, position_max: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Inverse of `normalise_position`, rounded and clipped to the servo's range."""
    q = np.asarray(q, dtype=np.float64)
    raw = np.where(direction > 0, q, 1.0 - q) * position_max
    return np.clip(np.round(raw), 0, position_max).astype(np.int64)


@dataclass
class SyncedReading:
    """One synchronised reading with its timing and the servo counts behind it.

    Attributes:
        sample: the features.
        servo_time: monotonic time at the middle of the bus read, s.
        sensor_time: monotonic time the FlX sample arrived (``nan`` without a sensor), s.
        position_counts: (2,) raw servo positions (`ServoState.position`).
        load_counts: (2,) signed load counts, the servo's own sign before the finger's
            ``load_sign`` (`ServoState.load`; not the unsigned `ServoState.load_register`).
        load: (2,) |load| of each finger in the config's ``load_unit`` (what thresholds use).
    """

    sample: HapticSample
    servo_time: float
    sensor_time: float
    position_counts: np.ndarray
    load_counts: np.ndarray
    load: np.ndarray


class HardwareHand(Hand):
    """The real hand: servos on a `DynamixelBus` and the FlX pads on an `FlxReader`.

    Args:
        config: see `HandConfig`.
        bus: an open bus to use instead of opening one from the config (tests).
        flx: a started reader to use instead of starting one from the config.
    """

    def __init__(self, config: HandConfig, *, bus: DynamixelBus | None = None,
                 flx: FlxReader | None = None):
        config.validate()
        self.config = config
        self._own_bus = bus is None
        self._own_flx = flx is None
        self.bus = bus or DynamixelBus(config.bus)
        self.flx = flx
        if self.flx is None and config.flx is not None:
            self.flx = FlxReader(config.flx)
        self._direction = np.array([f.direction for f in config.fingers])
        self._load_sign = np.array([f.load_sign for f in config.fingers], dtype=np.float64)
        self.offsets: np.ndarray | None = (None if config.motor_offsets is None
                                           else np.asarray(config.motor_offsets, dtype=float))
        self.setpoint = np.zeros(2)
        self._t0: float | None = None
        self._f0 = np.zeros(2)
        self._ended: str | None = None
        self._next_step = 0.0
        self.last: SyncedReading | None = None
        self.overload_stops = 0
        self._opened = False
        self.flx_calibration: FlxCalibration | None = None
        #: (2,) ``load_unit`` per load count of each finger's servo, known once the bus is open.
        self._load_scale: np.ndarray | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> HardwareHand:
        """Open the bus and the sensor, enable torque, load or run the offset calibration."""
        if self._opened:
            return self
        if not self.bus.is_open:
            self.bus.open()
        if self.flx is not None and self._own_flx:
            self.flx.start()
        self._position_max = np.array([self.bus.tables[f.servo_id].position_max
                                       for f in self.config.fingers], dtype=np.float64)
        self._load_scale = self.load_scales()
        self.bus.set_torque(True)
        self._opened = True
        if self.offsets is None:
            self.offsets = self._load_session_offsets()
        p = self.session_file
        if p is not None and p.exists():
            v_o = json.loads(p.read_text()).get("flx_v_o")
            if v_o is not None:
                self.flx_calibration = FlxCalibration(tuple(map(float, v_o)))
        return self

    def close(self) -> None:  # noqa: D102
        try:
            if self._opened and self.bus.is_open:
                try:
                    self.release()
                except HapticposeError:
                    pass
        finally:
            if self._own_bus:
                self.bus.close()
            if self.flx is not None and self._own_flx:
                self.flx.stop()
            self._opened = False

    def _require_open(self) -> None:
        if not self._opened:
            self.open()

    def load_scales(self) -> np.ndarray:
        """(2,) ``load_unit`` per load count of each finger's servo model (bus must be open).

        Raises:
            HandConfigError: a servo's model cannot give its load in ``load_unit``.
        """
        out = []
        for f in self.config.fingers:
            table = self.bus.tables[f.servo_id]
            try:
                out.append(table.load_scale(self.config.load_unit))
            except LoadUnitError as exc:
                raise HandConfigError(f"servo {f.servo_id}: {exc}") from None
        return np.array(out, dtype=np.float64)

    def _unit(self) -> str:
        return "%" if self.config.load_unit == LoadUnit.PERCENT.value else " mA"

    def _fmt(self, load: np.ndarray) -> str:
        return "[" + ", ".join(f"{v:.3g}{self._unit()}" for v in load) + "]"

    # ------------------------------------------------------------------ calibration
    @property
    def session_file(self) -> Path | None:
        """Where this session's calibration lives."""
        d = self.config.session_dir
        return None if d is None else Path(d) / "session.json"

    def _load_session_offsets(self) -> np.ndarray | None:
        p = self.session_file
        if p is None or not p.exists():
            return None
        try:
            data = json.loads(p.read_text())
            return np.asarray(data["motor_offsets"], dtype=np.float64).reshape(2)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise HandError(f"{p}: unreadable session calibration ({exc})") from None

    def calibrate_offsets(self) -> np.ndarray:
        """Close each finger from open until its tendon is taut; that position is its zero offset.

        Returns:
            (2,) normalised offsets, also stored in ``session_dir/session.json``.

        Raises:
            HandError: a tendon never became taut within the finger's travel.
        """
        self._require_open()
        cfg = self.config
        state = self.bus.read_state()
        q_start = normalise_position(state.position, self._position_max, self._direction)
        offsets = np.zeros(2)
        for k, finger in enumerate(cfg.fingers):
            q = q_start[k]
            q_end = min(1.0, q_start[k] + finger.max_travel)
            while True:
                state = self.bus.read_state()
                if abs(state.load[k]) * self._load_scale[k] >= cfg.taut_load:
                    offsets[k] = normalise_position(state.position, self._position_max,
                                                    self._direction)[k]
                    break
                if q >= q_end:
                    self._open_fingers()
                    raise HandError(f"calibration: servo {finger.servo_id}'s tendon never "
                                    f"reached |load| {cfg.taut_load:g}{self._unit()} within "
                                    f"{finger.max_travel} of travel")
                q += cfg.calibration_step
                goal = raw_position(np.array([q, q]), self._position_max, self._direction)[k]
                self.bus.write_goal_positions({finger.servo_id: int(goal)})
                time.sleep(cfg.control_period_s / 4)
        self.offsets = offsets
        self.setpoint = offsets.copy()
        self._open_fingers()
        self._update_session({
            "motor_offsets": offsets.tolist(), "calibrated_at": time.time(),
            "bus": {"port": cfg.bus.port, "protocol": cfg.bus.protocol, "ids": list(cfg.bus.ids)},
            "closing_load": cfg.closing_load, "load_unit": cfg.load_unit})
        return offsets

    def _update_session(self, entries: dict[str, Any]) -> None:
        p = self.session_file
        if p is None:
            return
        data: dict[str, Any] = {}
        if p.exists():
            try:
                data = json.loads(p.read_text())
            except (OSError, ValueError) as exc:
                raise HandError(f"{p}: unreadable session file ({exc})") from None
        data.update(entries)
        atomic_write_json(p, data)

    def calibrate_flx_reference(self, duration_s: float = 1.0, mass_g: float = 100.0
                                ) -> FlxCalibration:
        """The FlX 100 g reference calibration: V_o of each pad with ``mass_g`` resting on it.

        Zero the pads first (no load), then place the reference mass on both and call this. V_o
        goes into the session file and into every episode's settings (``flx_v_o_1/2``).

        Raises:
            FlxError: no sensor, or a pad that does not respond to the mass.
        """
        self._require_open()
        if self.flx is None:
            raise FlxError("this hand has no FlX sensor configured")
        self.flx_calibration = self.flx.calibrate_reference(duration_s, mass_g)
        self._update_session({"flx_v_o": list(self.flx_calibration.v_o),
                              "flx_reference_mass_g": mass_g})
        return self.flx_calibration

    @property
    def settings(self) -> dict[str, float]:
        """Session constants recorded with each episode (published columns 9–11).

        ``closing_load`` is in load counts of finger 1's servo, the published data's unit for
        that column (the load features' unit); it is known once the hand is open.
        """
        off = self.offsets if self.offsets is not None else np.full(2, np.nan)
        out = {"motor_offset_1": float(off[0]), "motor_offset_2": float(off[1])}
        if self._load_scale is not None:
            out["closing_load"] = round(float(self.config.closing_load)
                                        / float(self._load_scale[0]), 3)
        if self.flx_calibration is not None:
            out["flx_v_o_1"], out["flx_v_o_2"] = map(float, self.flx_calibration.v_o)
        return out

    # ------------------------------------------------------------------ reading
    def _read_synced(self) -> SyncedReading:
        t_start = time.monotonic()
        try:
            state: ServoState = self.bus.read_state()
        except ServoHardwareError as exc:
            if "overload" in exc.faults:
                self.overload_stop()
            raise
        servo_time = 0.5 * (t_start + state.time)
        if self.flx is not None:
            fs = self.flx.latest()
            force = np.asarray(fs.frame.counts, dtype=np.float64)
            sensor_time = fs.host_time
        else:
            force, sensor_time = np.zeros(2), float("nan")
        q = normalise_position(state.position, self._position_max, self._direction)
        load = state.load.astype(np.float64) * self._load_sign
        t = 0.0 if self._t0 is None else servo_time - self._t0
        sample = HapticSample(time=t, q=q, load=load, force=force - self._f0)
        self.last = SyncedReading(sample, servo_time, sensor_time, state.position.copy(),
                                  state.load.copy(),
                                  np.abs(state.load.astype(np.float64)) * self._load_scale)
        return self.last

    def read(self) -> HapticSample:  # noqa: D102
        self._require_open()
        return self._read_synced().sample

    # ------------------------------------------------------------------ motion
    def _write_setpoint(self, *, raise_hardware: bool = True) -> None:
        raw = raw_position(self.setpoint, self._position_max, self._direction)
        self.bus.write_goal_positions({f.servo_id: int(r) for f, r in
                                       zip(self.config.fingers, raw, strict=True)},
                                      raise_hardware=raise_hardware)

    def _open_fingers(self) -> None:
        if self.offsets is not None:
            self.setpoint = self.offsets.copy()
            self._write_setpoint(raise_hardware=False)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.asarray(self.offsets, dtype=np.float64)
        hi = np.minimum(1.0, lo + np.array([f.max_travel for f in self.config.fingers]))
        return lo, hi

    def overload_stop(self) -> None:
        """Release both tendons now (go to the zero offsets; torque off if that fails)."""
        self.overload_stops += 1
        self._ended = "load"
        try:
            if self.offsets is None:
                raise HandError("no offsets")
            self._open_fingers()
        except HapticposeError:
            try:
                self.bus.set_torque(False)
            except DynamixelError:
                pass

    def grasp(self) -> HapticSample:
        """Zero the pads, open, then close both fingers until each reaches ``closing_load``.

        Raises:
            HandError: the closing load was not reached within ``grasp_timeout_s``.
            EpisodeEnded: a load passed ``overload_limit`` while closing (tendons released).
        """
        self._require_open()
        cfg = self.config
        if self.offsets is None:
            self.calibrate_offsets()
        self._ended = None
        self._f0 = np.zeros(2)
        self._t0 = None
        self._open_fingers()
        time.sleep(cfg.control_period_s)
        if self.flx is not None:
            self.flx.zero()
        lo, hi = self._bounds()
        deadline = time.monotonic() + cfg.grasp_timeout_s
        while True:
            r = self._read_synced()
            load = r.load
            if (load > cfg.overload_limit).any():
                self.overload_stop()
                raise EpisodeEnded("load", f"overload while grasping: |load| {self._fmt(load)} > "
                                           f"{cfg.overload_limit:g}{self._unit()}")
            closing = load < cfg.closing_load
            if not closing.any():
                break
            if time.monotonic() > deadline or (self.setpoint[closing] >= hi[closing]).all():
                self._open_fingers()
                raise HandError(f"grasp: closing load {cfg.closing_load:g}{self._unit()} not "
                                f"reached (loads {self._fmt(load)}) within "
                                f"{cfg.grasp_timeout_s:g} s / the fingers' travel")
            self.setpoint = np.clip(self.setpoint + cfg.grasp_step * closing, lo, hi)
            self._write_setpoint()
            time.sleep(cfg.control_period_s / 4)
        self._t0 = r.servo_time
        self._f0 = r.sample.force.copy()
        self._next_step = time.monotonic() + cfg.control_period_s
        return self._read_synced().sample

    def apply(self, action: np.ndarray) -> HapticSample:  # noqa: D102
        self._require_open()
        a = self.clip_action(action)
        if self._ended is not None:
            raise EpisodeEnded(self._ended)
        if self._t0 is None:
            raise HandError("apply() before grasp()")
        lo, hi = self._bounds()
        self.setpoint = np.clip(self.setpoint + a, lo, hi)
        try:
            self._write_setpoint()
            delay = self._next_step - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._next_step = max(self._next_step + self.config.control_period_s,
                                  time.monotonic())
            r = self._read_synced()
        except ServoHardwareError as exc:
            if "overload" in exc.faults:
                if self._ended is None:
                    self.overload_stop()
                raise EpisodeEnded("load", str(exc)) from None
            raise
        load = r.load
        if (load > self.config.overload_limit).any():
            self.overload_stop()
            raise EpisodeEnded("load", f"overload stop: |load| {self._fmt(load)} > "
                                       f"{self.config.overload_limit:g}{self._unit()}; both "
                                       f"tendons released")
        if self.config.drop_load is not None and (load < self.config.drop_load).all():
            self._ended = "drop"
            self._open_fingers()
            raise EpisodeEnded("drop", f"object dropped: |load| {self._fmt(load)} < "
                                       f"{self.config.drop_load:g}{self._unit()}")
        return r.sample

    def release(self) -> None:  # noqa: D102
        if self._opened:
            self._open_fingers()
        self._ended = self._ended or "ok"

    @property
    def end_reason(self) -> str | None:  # noqa: D102
        return self._ended
