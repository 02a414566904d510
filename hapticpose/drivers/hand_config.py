"""`HandConfig`: what `HardwareHand` is given, read from the rig TOML and validated.

The TOML's keys are typed and ranged by `hapticpose.drivers.rig_config` (pydantic); the fields
that must fit together (servo IDs in finger order, closing below overload) are checked here.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hapticpose.drivers.dynamixel.config import BusConfig
from hapticpose.drivers.dynamixel.tables import LoadUnit
from hapticpose.drivers.flx.reader import FlxConfig
from hapticpose.errors import HapticposeError


class HandError(HapticposeError):
    """The hand cannot do what was asked (grasp not reached, calibration failed, bad config)."""


class HandConfigError(HandError, ValueError):
    """A bad hand configuration file or field."""


@dataclass
class FingerConfig:
    """One finger's actuator.

    Attributes:
        servo_id: its Dynamixel ID.
        direction: +1 if raw position grows as the finger closes, -1 otherwise.
        load_sign: multiplies the servo's signed load (the published fingers' signs are opposite).
        max_travel: normalised closing travel allowed past the zero offset.
    """

    servo_id: int
    direction: int = 1
    load_sign: int = 1
    max_travel: float = 0.6


@dataclass
class HandConfig:
    """Everything `HardwareHand` needs.

    Attributes:
        bus: the servo bus.
        fingers: the two fingers, finger 1 first.
        flx: the FlX sensor (``None``: forces read as 0, for a rig without the pads).
        object: name of the grasped object (recorded with every episode).
        control_period_s: one `apply` step (the published data: about 0.11 s).
        load_unit: unit of the four load thresholds: ``"percent"`` of the servo's stall torque
            or ``"mA"`` (`LoadUnit`); each servo's counts are converted with its model's table.
        closing_load: |load| each finger closes to in `grasp`, in ``load_unit``.
        overload_limit: |load| that triggers the overload stop (both tendons released).
        drop_load: both |load| below this after a grasp means the object fell (``None``: off).
        grasp_step: normalised increment per grasp iteration.
        grasp_timeout_s: give up closing after this long.
        taut_load: |load| that marks a taut tendon during offset calibration, in ``load_unit``.
        calibration_step: normalised increment per calibration iteration.
        session_dir: where the session's calibration is stored (``None``: not stored).
        motor_offsets: (2,) normalised zero offsets, if known (skips calibration).
    """

    bus: BusConfig
    fingers: tuple[FingerConfig, FingerConfig]
    flx: FlxConfig | None = None
    object: str = "unknown"
    control_period_s: float = 0.1
    load_unit: str = LoadUnit.PERCENT.value
    closing_load: float = 10.0
    overload_limit: float = 60.0
    drop_load: float | None = None
    grasp_step: float = 0.01
    grasp_timeout_s: float = 10.0
    taut_load: float = 1.0
    calibration_step: float = 0.005
    session_dir: str | None = None
    motor_offsets: tuple[float, float] | None = None

    def validate(self) -> None:
        """Raise `HandConfigError` on inconsistent fields."""
        if len(self.fingers) != 2:
            raise HandConfigError(f"the hand has two fingers, config lists {len(self.fingers)}")
        ids = tuple(f.servo_id for f in self.fingers)
        if tuple(self.bus.ids) != ids:
            raise HandConfigError(f"bus.ids {tuple(self.bus.ids)} must list the fingers' servo "
                                  f"IDs {ids} in finger order")
        for f in self.fingers:
            if f.direction not in (1, -1) or f.load_sign not in (1, -1):
                raise HandConfigError(f"finger servo {f.servo_id}: direction and load_sign must "
                                      f"be +1 or -1")
        if self.load_unit not in {u.value for u in LoadUnit}:
            raise HandConfigError(f"load_unit must be \"percent\" or \"mA\", got "
                                  f"{self.load_unit!r}")
        if not 0 < self.closing_load < self.overload_limit:
            raise HandConfigError(f"need 0 < closing_load ({self.closing_load}) < "
                                  f"overload_limit ({self.overload_limit})")
        if self.control_period_s <= 0 or self.grasp_step <= 0 or self.calibration_step <= 0:
            raise HandConfigError("control_period_s, grasp_step and calibration_step must be > 0")


def hand_config_from_dict(data: dict[str, Any], where: str = "hand config") -> HandConfig:
    """Build a `HandConfig` from the TOML table layout (see ``examples/hand.toml``).

    Raises:
        HandConfigError: a key of the wrong type, out of range, missing or unknown, or fields
            that do not fit together; the message names ``where`` and the key.
    """
    from hapticpose.drivers.rig_config import validate_rig

    rig = validate_rig(data, where)
    b = rig.bus
    bus = BusConfig(port=b.port, protocol=b.protocol, baudrate=b.baudrate, ids=tuple(b.ids),
                    models=dict(b.models) if b.models is not None else None,
                    control_table=b.control_table, latency_timer_ms=b.latency_timer_ms,
                    timeout_ms=b.timeout_ms, retries=b.retries, retry_flush_ms=b.retry_flush_ms)
    flx = None if rig.flx is None else FlxConfig(**rig.flx.model_dump())
    fingers = tuple(FingerConfig(**f.model_dump()) for f in rig.fingers)
    top = rig.model_dump(exclude={"bus", "flx", "fingers", "record", "motor_offsets"})
    cfg = HandConfig(bus=bus, fingers=fingers, flx=flx, **top,  # type: ignore[arg-type]
                     motor_offsets=None if rig.motor_offsets is None
                     else (float(rig.motor_offsets[0]), float(rig.motor_offsets[1])))
    try:
        cfg.bus.validate()
    except HapticposeError as exc:
        raise HandConfigError(f"{where} [bus]: {exc}") from None
    try:
        cfg.validate()
    except HandConfigError as exc:
        raise HandConfigError(f"{where}: {exc}") from None
    return cfg


def read_rig_toml(path: str | Path) -> dict[str, Any]:
    """The parsed rig TOML at ``path``.

    Raises:
        HandConfigError: missing or unreadable file, or bad TOML (the message names the file).
    """
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise HandConfigError(f"{p}: no such hand config file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise HandConfigError(f"{p}: cannot read the hand config ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise HandConfigError(f"{p}: bad TOML ({exc})") from None


def load_hand_config(path: str | Path) -> HandConfig:
    """Read and validate a rig TOML file.

    Raises:
        HandConfigError: missing file, bad TOML or bad fields (the message names the file).
    """
    return hand_config_from_dict(read_rig_toml(path), str(path))


def load_record_table(path: str | Path) -> dict[str, Any]:
    """The validated ``[record]`` table of the rig TOML at ``path`` (``{}`` when absent)."""
    from hapticpose.drivers.rig_config import validate_rig

    rig = validate_rig(read_rig_toml(path), str(path))
    return {} if rig.record is None else rig.record.model_dump(exclude_unset=True)
