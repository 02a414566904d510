"""Crash-safe episode recording: a per-step flushed journal, turned into a store episode at the end.

Each episode is journalled as JSON lines (``header``, one ``step`` per control step, ``end``),
flushed and fsync'ed per step, so ``kill -9`` loses at most the step in flight. When the episode
ends the journal becomes an `EpisodeStore` ``.npz`` (atomic) and is deleted; a journal left by a
crash is recovered into an episode the next time a recorder starts on the same directory.
Optional ROS 2 export writes each episode as an MCAP file of typed ROS 2 messages
(`hapticpose.data.mcap_bag`, the same topics as ``hapticpose export``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.data.store import EpisodeStore
from hapticpose.drivers.base import EpisodeEnded, Hand, HapticSample
from hapticpose.errors import HapticposeError

JOURNAL_DIR = "journal"
JOURNAL_SUFFIX = ".jsonl"


class RecorderError(HapticposeError):
    """A journal or store problem the recorder cannot recover from."""


def _floats(a: Any, n: int, what: str) -> list[float]:
    arr = np.asarray(a, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise RecorderError(f"{what} must have {n} values, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise RecorderError(f"{what} must be finite, got {arr.tolist()}")
    return arr.tolist()


class EpisodeJournal:
    """The open journal of one episode (use `EpisodeRecorder.begin`).

    Args:
        path: the journal file (created).
        header: name, object, settings.
        fsync: fsync after each step (on: a power cut loses at most one step too).
    """

    def __init__(self, path: Path, header: dict[str, Any], *, fsync: bool = True):
        self.path = path
        self.header = header
        self.fsync = fsync
        self.rows = 0
        self._fh = open(path, "x", encoding="utf-8")  # noqa: SIM115 - closed in finish/abort
        self._line({"kind": "header", **header})

    def _line(self, obj: dict[str, Any]) -> None:
        self._fh.write(json.dumps(obj, allow_nan=False) + "\n")
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())

    def append(self, time_s: float, features: np.ndarray, action: np.ndarray,
               pose: np.ndarray | None = None, setpoint: np.ndarray | None = None) -> None:
        """Journal one step: (6,) features at ``time_s``, the (2,) action applied from it.

        Args:
            time_s: seconds since the episode started.
            features: (6,) ``[q1, q2, L1, L2, F1, F2]``.
            action: (2,) actuator increments.
            pose: (3,) ``[x_mm, y_mm, theta_rad]`` if tracked.
            setpoint: (2,) servo set-points, if known.
        """
        row: dict[str, Any] = {"kind": "step", "t": float(time_s),
                               "features": _floats(features, 6, "features"),
                               "action": _floats(action, 2, "action")}
        if pose is not None:
            row["pose"] = _floats(pose, 3, "pose")
        if setpoint is not None:
            row["setpoint"] = _floats(setpoint, 2, "setpoint")
        self._line(row)
        self.rows += 1

    def close(self, reason: str) -> None:
        """Write the end line and close the file."""
        self._line({"kind": "end", "reason": reason})
        self._fh.close()

    def abort(self) -> None:
        """Close without an end line (the journal stays for recovery)."""
        if not self._fh.closed:
            self._fh.close()


def read_journal(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]], str | None]:
    """Parse a journal; a torn last line (the step in flight at a crash) is dropped.

    Returns:
        (header, steps, end reason or ``None`` when the episode never ended).

    Raises:
        RecorderError: no readable header, or a bad line before the last one.
    """
    p = Path(path)
    lines = p.read_bytes().split(b"\n")
    header, steps, reason = None, [], None
    for k, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
            kind = obj["kind"]
        except (ValueError, KeyError, TypeError):
            if k >= len(lines) - 2:  # the last (unterminated) line: torn by the crash
                break
            raise RecorderError(f"{p}: line {k + 1} is corrupt") from None
        if kind == "header":
            header = obj
        elif kind == "step":
            steps.append(obj)
        elif kind == "end":
            reason = obj.get("reason", "unknown")
    if header is None:
        raise RecorderError(f"{p}: journal has no header")
    return header, steps, reason


def journal_to_episode(header: dict[str, Any], steps: list[dict[str, Any]],
                       reason: str | None) -> Episode:
    """Build the `Episode` of a journal (``end_reason`` ``unknown`` when it never ended)."""
    if not steps:
        raise RecorderError(f"episode {header.get('name')!r} has no steps")
    # Keep rows with increasing time only (a clock hiccup must not lose the episode).
    keep, last = [], -math.inf
    for s in steps:
        if s["t"] > last:
            keep.append(s)
            last = s["t"]
    t = np.array([s["t"] for s in keep])
    has_pose = all("pose" in s for s in keep)
    has_set = all("setpoint" in s for s in keep)
    return Episode(
        name=header["name"], object=header.get("object", "unknown"),
        time=t - t[0],
        features=np.array([s["features"] for s in keep]),
        action=np.array([s["action"] for s in keep]),
        pose=np.array([s["pose"] for s in keep]) if has_pose else None,
        setpoint=np.array([s["setpoint"] for s in keep]) if has_set else None,
        end_reason=reason if reason in ("drop", "load", "ok") else "unknown",
        settings={k: float(v) for k, v in header.get("settings", {}).items()},
        source=str(header.get("source", "")), plan=header.get("plan"),
    )


class EpisodeRecorder:
    """Journals episodes into an `EpisodeStore` directory and recovers crashed ones.

    Args:
        out: the store directory (journals live in ``out/journal/``).
        fsync: fsync every step.
    """

    def __init__(self, out: str | Path, *, fsync: bool = True):
        self.store = EpisodeStore(out)
        self.journal_dir = Path(out) / JOURNAL_DIR
        self.fsync = fsync

    def leftover_journals(self) -> list[Path]:
        """Journals of episodes that did not finish (crash)."""
        if not self.journal_dir.is_dir():
            return []
        return sorted(self.journal_dir.glob(f"*{JOURNAL_SUFFIX}"))

    def recover(self) -> list[Episode]:
        """Turn every leftover journal into a store episode; empty ones are removed.

        Returns:
            The recovered episodes (``end_reason`` ``unknown`` when the crash cut them short).
        """
        out = []
        for p in self.leftover_journals():
            header, steps, reason = read_journal(p)
            if steps:
                ep = journal_to_episode(header, steps, reason)
                self.store.write([ep])
                out.append(ep)
            p.unlink()
        return out

    def begin(self, name: str, object_name: str, settings: dict[str, float] | None = None,
              plan: str | None = None) -> EpisodeJournal:
        """Start journalling an episode called ``name`` (must be new in this directory)."""
        self.journal_dir.mkdir(parents=True, exist_ok=True)
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
        path = self.journal_dir / f"{safe}{JOURNAL_SUFFIX}"
        if path.exists():
            raise RecorderError(f"{path}: a journal of that name exists; run recovery first")
        return EpisodeJournal(path, {"name": name, "object": object_name,
                                     "settings": dict(settings or {}), "plan": plan,
                                     "started": time.time()}, fsync=self.fsync)

    def finish(self, journal: EpisodeJournal, reason: str) -> Episode:
        """End an episode: journal → store episode (atomic), then the journal is removed."""
        journal.close(reason)
        header, steps, end = read_journal(journal.path)
        ep = journal_to_episode(header, steps, end)
        self.store.write([ep])
        journal.path.unlink()
        return ep


#: A policy maps (rng, latest sample) to a (2,) action.
Policy = Callable[[np.random.Generator, HapticSample], np.ndarray]


def random_policy(low: np.ndarray, high: np.ndarray) -> Policy:
    """Uniform random actions within the bounds (the published data's random rollouts)."""
    lo, hi = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    return lambda rng, _sample: rng.uniform(lo, hi)


@dataclass
class RecordConfig:
    """Options of ``hapticpose record``.

    Attributes:
        out: the store directory.
        episodes: how many episodes.
        steps: the most steps per episode.
        seed: seed of the random policy.
        name_prefix: episodes are named ``<prefix>_<object>_<time>_itr_<i>``.
        rosbag: also write every recorded episode as ``{i:04d}_{name}.mcap`` (typed ROS 2
            messages) into this directory.
        fsync: fsync the journal every step.
        joint_rad_per_unit: (2,) radians per normalised actuator unit for the MCAP joint states
            (``None``: the X-series resolution, `DEFAULT_JOINT_SERVO`).
    """

    out: str
    episodes: int = 1
    steps: int = 200
    seed: int = 0
    name_prefix: str = "rec"
    rosbag: str | None = None
    fsync: bool = True
    joint_rad_per_unit: tuple[float, float] | None = None


#: Called with each sample and the action applied from it (a live view, for instance).
SampleHook = Callable[[HapticSample, np.ndarray], None]


def record_episode(hand: Hand, recorder: EpisodeRecorder, name: str, object_name: str,
                   policy: Policy, rng: np.random.Generator, steps: int,
                   settings: dict[str, float] | None = None,
                   on_step: Callable[[int], None] | None = None,
                   on_sample: SampleHook | None = None) -> Episode:
    """Grasp, run ``policy`` for up to ``steps`` steps, release; journalled as it goes.

    ``settings`` default to the hand's ``settings`` after the grasp (calibrated offsets).
    """
    try:
        sample = hand.grasp()
    except EpisodeEnded as exc:
        raise RecorderError(f"episode {name}: the grasp failed ({exc})") from None
    if settings is None:
        settings = dict(getattr(hand, "settings", {}) or {})
    settings = {k: float(v) for k, v in settings.items() if math.isfinite(float(v))}
    journal = recorder.begin(name, object_name, settings)
    reason = "ok"
    try:
        for k in range(steps):
            action = hand.clip_action(policy(rng, sample))
            setpoint = getattr(hand, "setpoint", None)
            journal.append(sample.time, sample.features, action, hand.true_pose(),
                           None if setpoint is None else np.asarray(setpoint, dtype=float))
            if on_step is not None:
                on_step(k)
            if on_sample is not None:
                on_sample(sample, action)
            try:
                sample = hand.apply(action)
            except EpisodeEnded as exc:
                reason = exc.reason
                break
    except BaseException:
        journal.abort()
        raise
    hand.release()
    return recorder.finish(journal, reason)


def record_episodes(hand: Hand, cfg: RecordConfig, object_name: str,
                    settings: dict[str, float] | None = None,
                    progress: Callable[[int, int], None] | None = None,
                    on_sample: SampleHook | None = None) -> list[Episode]:
    """Recover leftover journals, then record ``cfg.episodes`` random-action episodes."""
    if cfg.rosbag and Path(cfg.rosbag).exists() and not Path(cfg.rosbag).is_dir():
        raise RecorderError(f"{cfg.rosbag}: --rosbag must be a directory, this is a file")
    recorder = EpisodeRecorder(cfg.out, fsync=cfg.fsync)
    recovered = recorder.recover()
    rng = np.random.default_rng(cfg.seed)
    policy = random_policy(hand.action_low, hand.action_high)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    out = []
    for i in range(cfg.episodes):
        name = f"{cfg.name_prefix}_{object_name}_{stamp}_itr_{i}"
        out.append(record_episode(hand, recorder, name, object_name, policy, rng, cfg.steps,
                                  settings, on_sample=on_sample))
        if progress is not None:
            progress(i + 1, cfg.episodes)
    if cfg.rosbag:
        export_rosbag(recovered + out, cfg.rosbag, cfg.joint_rad_per_unit)
    return out


#: Servo whose resolution converts normalised positions to radians unless told otherwise.
DEFAULT_JOINT_SERVO = "XM430-W350"


def export_rosbag(episodes: list[Episode], path: str | Path,
                  joint_rad_per_unit: tuple[float, float] | None = None) -> list[Path]:
    """Write each episode as ``path/{i:04d}_{name}.mcap`` with typed ROS 2 messages.

    Topics as `hapticpose.data.mcap_bag` (joint states, haptic samples, truth when known), each
    file a one-episode MCAP that Foxglove opens and ``hapticpose data convert`` reads back.

    Raises:
        RecorderError: ``path`` is a file, or one of the files exists already.
    """
    from hapticpose.data.mcap_bag import write_episode_mcap
    from hapticpose.drivers.dynamixel.tables import MODELS_BY_NAME, radians_per_normalised_unit

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise RecorderError(f"{p}: the ROS 2 export needs a directory, this is a file")
    if joint_rad_per_unit is None:
        r = radians_per_normalised_unit(MODELS_BY_NAME[DEFAULT_JOINT_SERVO])
        joint_rad_per_unit = (r, r)
    names = [p / f"{i:04d}_{_safe_name(ep.name)}.mcap" for i, ep in enumerate(episodes)]
    clash = [n for n in names if n.exists()]
    if clash:
        raise RecorderError(f"{clash[0]}: exists already")
    for ep, target in zip(episodes, names, strict=True):
        write_episode_mcap(target, ep, joint_rad_per_unit)
    return names


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:180] or "episode"
