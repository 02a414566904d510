"""Crash-safe episode recording: a per-step flushed journal, turned into a store episode at the end.

Each episode is journalled as JSON lines (``header``, one ``step`` per control step, ``end``),
flushed and fsync'ed per step, so ``kill -9`` loses at most the step in flight. When the episode
ends the journal becomes an `EpisodeStore` ``.npz`` (atomic) and is deleted; a journal left by a
crash is recovered into an episode the next time a recorder starts on the same directory.
Optional ROS 2 bag export uses ``rosbags`` (imported only when asked for).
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
        rosbag: also export every recorded episode to this ROS 2 bag directory.
        fsync: fsync the journal every step.
    """

    out: str
    episodes: int = 1
    steps: int = 200
    seed: int = 0
    name_prefix: str = "rec"
    rosbag: str | None = None
    fsync: bool = True


def record_episode(hand: Hand, recorder: EpisodeRecorder, name: str, object_name: str,
                   policy: Policy, rng: np.random.Generator, steps: int,
                   settings: dict[str, float] | None = None,
                   on_step: Callable[[int], None] | None = None) -> Episode:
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
                    progress: Callable[[int, int], None] | None = None) -> list[Episode]:
    """Recover leftover journals, then record ``cfg.episodes`` random-action episodes."""
    recorder = EpisodeRecorder(cfg.out, fsync=cfg.fsync)
    recovered = recorder.recover()
    rng = np.random.default_rng(cfg.seed)
    policy = random_policy(hand.action_low, hand.action_high)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    out = []
    for i in range(cfg.episodes):
        name = f"{cfg.name_prefix}_{object_name}_{stamp}_itr_{i}"
        out.append(record_episode(hand, recorder, name, object_name, policy, rng, cfg.steps,
                                  settings))
        if progress is not None:
            progress(i + 1, cfg.episodes)
    if cfg.rosbag:
        export_rosbag(recovered + out, cfg.rosbag)
    return out


#: Topics of the ROS bag export → (message type, episode field).
ROSBAG_TOPICS: dict[str, str] = {
    "/hapticpose/features": "features", "/hapticpose/action": "action",
    "/hapticpose/pose": "pose",
}


def export_rosbag(episodes: list[Episode], path: str | Path) -> Path:
    """Write episodes to a ROS 2 bag (sqlite3, format version 8), one message per row.

    Topics carry ``std_msgs/msg/Float64MultiArray``; episodes follow each other in time
    (1 s apart); ``/hapticpose/episode`` (``std_msgs/msg/String``) marks each start.

    Raises:
        RecorderError: rosbags missing, or the bag directory exists.
    """
    try:
        from rosbags.rosbag2 import Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise RecorderError("ROS bag export needs rosbags (pip install rosbags)") from None
    p = Path(path)
    if p.exists():
        raise RecorderError(f"{p}: ROS bag directory exists already")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    arr_t, str_t = "std_msgs/msg/Float64MultiArray", "std_msgs/msg/String"
    Arr, Str = ts.types[arr_t], ts.types[str_t]
    Layout = ts.types["std_msgs/msg/MultiArrayLayout"]
    Dim = ts.types["std_msgs/msg/MultiArrayDimension"]
    with Writer(p, version=8) as w:
        conns = {topic: w.add_connection(topic, arr_t, typestore=ts) for topic in ROSBAG_TOPICS}
        marker = w.add_connection("/hapticpose/episode", str_t, typestore=ts)
        t0 = 0
        for ep in episodes:
            w.write(marker, t0, ts.serialize_cdr(Str(data=ep.name), str_t))
            for topic, key in ROSBAG_TOPICS.items():
                values = getattr(ep, key)
                if values is None:
                    continue
                dim = [Dim(label=key, size=values.shape[1], stride=values.shape[1])]
                for row, t in zip(values, ep.time, strict=True):
                    msg = Arr(layout=Layout(dim=dim, data_offset=0),
                              data=np.ascontiguousarray(row, dtype=np.float64))
                    w.write(conns[topic], t0 + int(round(t * 1e9)), ts.serialize_cdr(msg, arr_t))
            t0 += int(round((ep.time[-1] + 1.0) * 1e9))
    return p
