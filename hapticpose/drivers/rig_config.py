"""The rig TOML (``examples/hand.toml``) as pydantic models: every key typed, ranged and known.

`validate_rig` turns a parsed TOML document into a `RigToml` or raises `RigConfigError` with one
line naming the file and the key (``hand.toml: key bus.ids[0]: ...``). Types are strict (TOML has
native integers, floats, strings and booleans, so ``ids = ["1"]`` is an error, not a
conversion); an integer is accepted where a float is asked for. pydantic is imported only here.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from hapticpose.drivers.hand_config import HandConfigError


class RigConfigError(HandConfigError):
    """A rig TOML key of the wrong type, out of range, missing or unknown."""


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class BusToml(_Table):
    """``[bus]``: the servo bus (see `hapticpose.drivers.dynamixel.config.BusConfig`)."""

    port: str = Field(min_length=1)
    protocol: float = 2.0
    baudrate: int = Field(1_000_000, gt=0)
    ids: list[int] = Field(default_factory=lambda: [1, 2], min_length=1)
    models: dict[int, str] | None = None
    control_table: str | None = None
    latency_timer_ms: float = Field(16.0, gt=0, le=1000)
    timeout_ms: float | None = Field(None, gt=0, le=60_000)
    retries: int = Field(2, ge=0, le=100)
    retry_flush_ms: float = Field(2.0, ge=0, le=10_000)

    @field_validator("protocol", mode="before")
    @classmethod
    def _protocol(cls, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or float(v) not in (1.0, 2.0):
            raise ValueError("protocol must be 1 or 2")
        return float(v)

    @field_validator("ids")
    @classmethod
    def _ids(cls, v: list[int]) -> list[int]:
        bad = [i for i in v if not 0 <= i <= 252]
        if bad:
            raise ValueError(f"servo IDs must be in 0..252, got {bad}")
        if len(set(v)) != len(v):
            raise ValueError(f"servo IDs must be distinct, got {v}")
        return v

    @field_validator("models", mode="before")
    @classmethod
    def _model_keys(cls, v: Any) -> Any:
        # TOML table keys are strings: { 1 = "XM430-W350" } arrives as {"1": ...}.
        if not isinstance(v, dict):
            return v
        out: dict[int, Any] = {}
        for k, name in v.items():
            if not (isinstance(k, str) and k.isdigit()):
                raise ValueError(f"keys must be servo IDs (integers), got {k!r}")
            out[int(k)] = name
        return out


class FlxToml(_Table):
    """``[flx]``: the FlX-finger sensor (see `hapticpose.drivers.flx.reader.FlxConfig`)."""

    port: str = Field(min_length=1)
    baudrate: int = Field(115200, gt=0)
    read_timeout_s: float = Field(0.02, gt=0, le=10)
    write_timeout_s: float = Field(0.5, gt=0, le=60)
    reconnect_interval_s: float = Field(0.1, gt=0, le=60)
    buffer_size: int = Field(512, ge=1, le=1_000_000)
    max_age_s: float = Field(0.25, gt=0, le=60)
    command_timeout_s: float = Field(1.0, gt=0, le=600)


class FingerToml(_Table):
    """One ``[[fingers]]`` entry (see `hapticpose.drivers.hand_config.FingerConfig`)."""

    servo_id: int = Field(ge=0, le=252)
    direction: Literal[1, -1] = 1
    load_sign: Literal[1, -1] = 1
    max_travel: float = Field(0.6, gt=0, le=1)


class RecordToml(_Table):
    """``[record]``: defaults of ``hapticpose record`` (its options override them)."""

    episodes: int = Field(1, ge=1, le=1_000_000)
    steps: int = Field(200, ge=1, le=10_000_000)
    seed: int = 0
    name_prefix: str = Field("rec", min_length=1)
    rosbag: str | None = None
    fsync: bool = True


class RigToml(_Table):
    """The whole rig TOML (see `hapticpose.drivers.hand_config.HandConfig` for the meaning)."""

    object: str = "unknown"
    control_period_s: float = Field(0.1, gt=0, le=60)
    #: The unit of closing_load, overload_limit, taut_load and drop_load: no default, because a
    #: threshold in the wrong unit is silently wrong by a model-dependent factor.
    load_unit: Literal["percent", "mA"]
    closing_load: float = Field(10.0, gt=0)
    overload_limit: float = Field(60.0, gt=0)
    drop_load: float | None = Field(None, ge=0)
    grasp_step: float = Field(0.01, gt=0, le=1)
    grasp_timeout_s: float = Field(10.0, gt=0, le=3600)
    taut_load: float = Field(1.0, gt=0)
    calibration_step: float = Field(0.005, gt=0, le=1)
    session_dir: str | None = None
    motor_offsets: list[float] | None = Field(None, min_length=2, max_length=2)
    bus: BusToml
    fingers: list[FingerToml] = Field(min_length=2, max_length=2)
    flx: FlxToml | None = None
    record: RecordToml | None = None

    @field_validator("motor_offsets")
    @classmethod
    def _offsets(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and not all(0.0 <= x <= 1.0 for x in v):
            raise ValueError(f"offsets are normalised positions in [0, 1], got {v}")
        return v


_HINTS = {
    ("load_unit",): 'the unit of closing_load, overload_limit, taut_load and drop_load: "percent" '
                    '(of the servo\'s stall torque) or "mA" (see docs/hardware.md)',
}


def _loc(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("function-after", "function-before") or str(part).startswith("function-"):
            continue
        else:
            out += f".{part}" if out else str(part)
    return out or "(top level)"


def _line(err: dict[str, Any], model: type[BaseModel]) -> str:
    loc = tuple(err.get("loc", ()))
    key = _loc(loc)
    kind = err.get("type", "")
    if kind == "missing":
        hint = _HINTS.get(loc)
        return f"missing key {key}" + (f" ({hint})" if hint else "")
    if kind == "extra_forbidden":
        parent = model
        for part in loc[:-1]:  # find the table the unknown key sits in, to list its keys
            field = parent.model_fields.get(str(part)) if isinstance(part, str) else None
            ann = getattr(field, "annotation", None)
            inner = [a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type)
                     and issubclass(a, BaseModel)]
            if inner:
                parent = inner[0]
        return f"unknown key {key} (known: {', '.join(parent.model_fields)})"
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    got = repr(err.get("input"))
    if len(got) > 60:
        got = got[:57] + "..."
    return f"key {key}: {msg} (got {got})"


def validate_rig(data: Any, where: str) -> RigToml:
    """Validate a parsed rig TOML document.

    Args:
        data: what `tomllib` returned.
        where: the file name, for messages.

    Raises:
        RigConfigError: one line naming ``where`` and the first bad key (and how many more).
    """
    if not isinstance(data, dict):
        raise RigConfigError(f"{where}: a rig TOML document is a table of keys")
    try:
        return RigToml.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
        raise RigConfigError(f"{where}: {_line(errors[0], RigToml)}{more}") from None
