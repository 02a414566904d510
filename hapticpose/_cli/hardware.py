"""``hapticpose hand probe``, ``record`` and ``emulate dynamixel|flx|hand``."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

from hapticpose._cli.common import (
    SEED,
    CliError,
    float_range,
    int_range,
    stderr_console,
    write_json,
)
from hapticpose._cli.live import SampleLogger, add_rerun_args, open_view


@dataclass
class ProbeConfig:
    """Options of ``hand probe``."""

    port: str
    protocol: float = 2.0
    ids: tuple[int, ...] = (1, 2)
    baudrate: int = 1_000_000
    latency_timer_ms: float = 16.0
    retries: int = 2
    json: bool = False
    control_table: str | None = None


@dataclass
class RecordCliConfig:
    """Options of ``record`` (``None``: take the value from the TOML's [record] table)."""

    config: str
    out: str
    episodes: int | None = None
    steps: int | None = None
    seed: int | None = None
    rosbag: str | None = None


@dataclass
class EmulateConfig:
    """Options of ``emulate``."""

    device: str
    protocol: float = 2.0
    ids: tuple[int, ...] = (1, 2)
    model: str | None = None
    rate_hz: float = 100.0
    link_dir: str | None = None
    write_config: str | None = None
    seed: int = 0
    duration_s: float | None = None


def _ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--ids takes comma-separated integers, got {text!r}") from None
    if not ids:
        raise argparse.ArgumentTypeError("--ids is empty")
    return ids


def _baud(text: str) -> int:
    """An argparse type: one of the baud rates dynamixel_sdk accepts (`SDK_BAUDRATES`)."""
    from hapticpose.drivers.dynamixel.tables import SDK_BAUDRATES

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value not in SDK_BAUDRATES:
        raise argparse.ArgumentTypeError(
            f"must be a baud rate dynamixel_sdk accepts "
            f"({', '.join(map(str, SDK_BAUDRATES))}), got {value}")
    return value


def _protocol(text: str) -> float:
    if text not in ("1", "2", "1.0", "2.0"):
        raise argparse.ArgumentTypeError(f"--protocol must be 1 or 2, got {text!r}")
    return float(text)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``hand``, ``record`` and ``emulate``."""
    hand = sub.add_parser("hand", help="talk to a real hand's servos (hand probe)")
    hsub = hand.add_subparsers(dest="hand_command", required=True, metavar="{probe}")
    p = hsub.add_parser("probe", help="ping the servos and read each once")
    p.add_argument("--port", required=True)
    p.add_argument("--protocol", type=_protocol, default=2.0, help="Dynamixel protocol, 1 or 2")
    p.add_argument("--ids", type=_ids, default=(1, 2), help="servo IDs, e.g. 1,2")
    p.add_argument("--baud", type=_baud, default=1_000_000)
    p.add_argument("--latency-ms", type=float_range(0, open_lo=True), default=16.0,
                   help="USB adapter latency timer (sets the reply timeout)")
    p.add_argument("--retries", type=int_range(0), default=2)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--control-table", default=None, metavar="MODEL",
                   help="control table for servos of an unknown model number (a compatible "
                        "model, e.g. XM430-W350; the rig TOML's [bus] control_table)")
    p.set_defaults(func=lambda a: hand_probe(ProbeConfig(
        a.port, a.protocol, a.ids, a.baud, a.latency_ms, a.retries, a.json, a.control_table)))

    r = sub.add_parser("record", help="record episodes from a real (or emulated) hand")
    r.add_argument("--config", required=True, metavar="HAND.toml")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--episodes", type=int_range(1), default=None)
    r.add_argument("--steps", type=int_range(1), default=None)
    r.add_argument("--seed", type=SEED, default=None)
    r.add_argument("--rosbag", default=None, metavar="DIR",
                   help="also write each episode as a typed ROS 2 MCAP file into DIR")
    add_rerun_args(r)
    r.set_defaults(func=lambda a: record(RecordCliConfig(a.config, a.out, a.episodes, a.steps,
                                                         a.seed, a.rosbag), open_view(a, "record")))

    e = sub.add_parser("emulate", help="run a Dynamixel bus or FlX sensor emulator on a pty")
    e.add_argument("device", choices=("dynamixel", "flx", "hand"))
    e.add_argument("--protocol", type=_protocol, default=2.0)
    e.add_argument("--ids", type=_ids, default=(1, 2))
    e.add_argument("--model", default=None, help="servo model (default XM430-W350 / MX-28)")
    e.add_argument("--rate-hz", type=float_range(0, open_lo=True), default=100.0,
                   help="FlX sample rate")
    e.add_argument("--link-dir", default=None, help="directory for the stable port symlinks")
    e.add_argument("--write-config", default=None, metavar="HAND.toml",
                   help="(hand) write a hand config pointing at the emulators")
    e.add_argument("--seed", type=SEED, default=0)
    e.add_argument("--duration", type=float_range(0), default=None,
                   help="stop after this many seconds")
    e.set_defaults(func=lambda a: emulate(EmulateConfig(
        a.device, a.protocol, a.ids, a.model, a.rate_hz, a.link_dir, a.write_config, a.seed,
        a.duration)))


def hand_probe(cfg: ProbeConfig) -> int:
    """Run the probe and print its result."""
    from hapticpose.drivers.dynamixel.config import BusConfig
    from hapticpose.drivers.dynamixel.probe import probe

    result = probe(BusConfig(port=cfg.port, protocol=cfg.protocol, baudrate=cfg.baudrate,
                             ids=cfg.ids, latency_timer_ms=cfg.latency_timer_ms,
                             retries=cfg.retries, control_table=cfg.control_table))
    if cfg.json:
        write_json(result, None)
    else:
        for s in result["servos"]:
            physical = [f"{s['load_percent']:g} % of stall torque"
                        if s["load_percent"] is not None else None,
                        f"{s['load_ma']:g} mA" if s["load_ma"] is not None else None]
            shown = ", ".join(x for x in physical if x)
            print(f"servo {s['id']}: {s['model']} (model number {s['model_number']}), position "
                  f"{s['position']}, load {s['load']} counts" + (f" ({shown})" if shown else ""))
        print(f"{result['ms_per_cycle']:.2f} ms per read cycle")
    return 0


def record(cfg: RecordCliConfig, view=None) -> int:  # noqa: ANN001
    """Record episodes as the TOML and the options say (streamed to a Rerun ``view`` if given)."""
    from pathlib import Path

    from rich.progress import Progress

    from hapticpose.data import check_outputs
    from hapticpose.drivers.hand_config import load_hand_config, load_record_table
    from hapticpose.drivers.hardware_hand import HardwareHand
    from hapticpose.drivers.recorder import JOURNAL_DIR, RecordConfig, record_episodes

    hand_cfg = load_hand_config(cfg.config)
    rec = RecordConfig(out=cfg.out, **load_record_table(cfg.config))
    for key in ("episodes", "steps", "seed", "rosbag"):
        if getattr(cfg, key) is not None:
            setattr(rec, key, getattr(cfg, key))
    # The outputs, before the hand is opened (the TOML is only read so far). A folder holding
    # a journal is a recording that crashed before its first episode was stored: recording
    # into it again recovers it, so it passes as a plain folder.
    journal = bool(str(cfg.out).strip()) and (Path(cfg.out) / JOURNAL_DIR).is_dir()
    check_outputs([("--out", cfg.out, "dir" if journal else "store"),
                   ("--rosbag" if cfg.rosbag else "[record] rosbag", rec.rosbag, "dir"),
                   (f"{cfg.config}: session_dir", hand_cfg.session_dir, "dir")])
    if hand_cfg.session_dir is None:
        # Each recording run is a session with its own offset calibration, kept beside the data.
        hand_cfg.session_dir = str(Path(cfg.out) / "sessions" / time.strftime("%Y-%m-%d_%H-%M-%S"))
    if rec.episodes < 1 or rec.steps < 1:
        raise CliError("--episodes and --steps must be >= 1")
    err = stderr_console()
    with HardwareHand(hand_cfg) as hand, Progress(console=err, transient=True) as prog:
        hand.open()
        rec.joint_rad_per_unit = _joint_rad_per_unit(hand, hand_cfg)
        task = prog.add_task("recording episodes", total=rec.episodes)
        eps = record_episodes(hand, rec, hand_cfg.object, None,
                              progress=lambda done, _n: prog.update(task, completed=done),
                              on_sample=SampleLogger(view, hand) if view else None)
    if view is not None:
        view.close()
    for ep in eps:
        err.print(f"{ep.name}: {len(ep)} steps, ended {ep.end_reason}", highlight=False)
    err.print(f"wrote {len(eps)} episodes to {cfg.out}", highlight=False)
    return 0


def _joint_rad_per_unit(hand, hand_cfg) -> tuple[float, float]:  # noqa: ANN001
    """Radians per normalised position unit of each finger's servo (the MCAP joint states)."""
    from hapticpose.drivers.dynamixel.tables import radians_per_normalised_unit

    r = [radians_per_normalised_unit(hand.bus.tables[f.servo_id]) for f in hand_cfg.fingers]
    return (r[0], r[1])


def emulate(cfg: EmulateConfig) -> int:
    """Run emulators until Ctrl-C (or ``--duration``), printing their port paths."""
    import numpy as np

    from hapticpose.data import check_outputs
    from hapticpose.drivers.emulators import (
        DynamixelEmulator,
        FlxEmulator,
        ServoSpec,
        default_servos,
    )

    if cfg.write_config is not None and cfg.device != "hand":
        raise CliError("--write-config needs the 'hand' emulator")
    # Before any pty is opened: a bad path would otherwise fail with the emulators running.
    check_outputs([("--write-config", cfg.write_config, "file"),
                   ("--link-dir", cfg.link_dir, "dir")])
    devices = []
    try:
        if cfg.device in ("dynamixel", "hand"):
            servos = default_servos(cfg.protocol, cfg.ids)
            if cfg.model:
                servos = [ServoSpec(**{**s.__dict__, "model": cfg.model}) for s in servos]
            dxl = DynamixelEmulator(cfg.protocol, servos, link_dir=cfg.link_dir).start()
            devices.append(dxl)
            print(f"dynamixel (Protocol {cfg.protocol:g}, ids {','.join(map(str, cfg.ids))}): "
                  f"{dxl.path} (-> {dxl.device_path})", flush=True)
        if cfg.device in ("flx", "hand"):
            flx = FlxEmulator(rate_hz=cfg.rate_hz, rng=np.random.default_rng(cfg.seed),
                              link_dir=cfg.link_dir).start()
            devices.append(flx)
            print(f"flx ({cfg.rate_hz:g} Hz): {flx.path} (-> {flx.device_path})", flush=True)
        if cfg.write_config is not None:
            _write_hand_toml(cfg, devices[0].path, devices[1].path)
            print(f"hand config: {cfg.write_config}", flush=True)
        print("running; Ctrl-C to stop", file=sys.stderr, flush=True)
        t_end = None if cfg.duration_s is None else time.monotonic() + cfg.duration_s
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        for d in devices:
            d.stop()
    return 0


def _write_hand_toml(cfg: EmulateConfig, dxl_path: str, flx_path: str) -> None:
    from pathlib import Path

    from hapticpose.data.store import atomic_write_bytes
    from hapticpose.drivers.dynamixel.tables import MODELS_BY_NAME, LoadUnitError
    from hapticpose.drivers.emulators import default_servos

    ids = list(cfg.ids)
    # The emulated contact model closes to about 100 load counts; thresholds are physical, so
    # give them in the emulated model's percent of stall torque.
    model = MODELS_BY_NAME[cfg.model or default_servos(cfg.protocol, cfg.ids)[0].model]
    unit = "percent"
    try:
        model.load_scale(unit)
    except LoadUnitError:  # no stall current in its table: Present Current in mA still works
        unit = "mA"
    closing, overload, taut = (round(model.load_to(c, unit), 3) for c in (100, 600, 10))
    text = f"""# Hand config for the emulators started by `hapticpose emulate hand`.
object = "emulated"
control_period_s = 0.05
# Thresholds in {unit} ({model.name}: 100 load counts = {closing} {unit}).
load_unit = "{unit}"
closing_load = {closing}
overload_limit = {overload}
taut_load = {taut}

[bus]
port = "{dxl_path}"
protocol = {int(cfg.protocol)}
baudrate = 1000000
ids = {ids}
latency_timer_ms = 1.0
# The emulator is a Python process sharing the CPU: on a busy machine it can be descheduled for
# tens of ms, longer than a real servo's timeout, so be generous (docs/hardware.md, Emulators).
retries = 4
timeout_ms = 50.0

[flx]
port = "{flx_path}"
baudrate = 115200

[[fingers]]
servo_id = {ids[0]}
load_sign = 1

[[fingers]]
servo_id = {ids[1]}
load_sign = 1

[record]
episodes = 1
steps = 20
"""
    atomic_write_bytes(Path(cfg.write_config), text.encode())
