"""Episodes (and estimates) as MCAP files of typed ROS 2 messages, and back: the `mcap` seam.

One file holds one episode. Topics (`hapticpose.data.ros2_msgs.TOPICS`), one message per row,
stamped with the row's episode time (seconds from 0, also the MCAP log time):

- ``/hapticpose/estimate`` ``geometry_msgs/msg/PoseWithCovarianceStamped`` — when an estimate is
  given; metres, quaternion of θ about z, 6 × 6 covariance in m²/rad².
- ``/hapticpose/truth`` ``geometry_msgs/msg/PoseStamped`` — where the true pose is known.
- ``/hapticpose/joint_states`` ``sensor_msgs/msg/JointState`` — actuator positions in radians
  (normalised position × the servo's radians per normalised unit), loads as effort in servo load
  units.
- ``/hapticpose/haptic`` ``hapticpose_msgs/msg/HapticSample`` — the raw sample (normalised q,
  loads, pad forces) and the action applied from it; its definition is the channel's schema.

A metadata record ``hapticpose.episode`` keeps what has no message (name, object, end reason,
session settings, the joint scale), so `read_episode_mcap` gives back the same `Episode`.

Writing uses the ``mcap`` package with a vectorised CDR encoder (`ros2_msgs.CdrLayout`); reading
uses ``mcap_ros2``'s decoder, so files written by other tools (a lab's ``ros2 bag record -s mcap``)
read the same way; ROS 2 bag directories (sqlite3 or MCAP storage) are read with ``rosbags`` (the
optional ``ros`` extra), which takes the message definitions from the bag. All three packages are
imported inside the functions only.
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapticpose.data import ros2_msgs as msgs
from hapticpose.data.episode import Episode
from hapticpose.data.errors import DatasetError
from hapticpose.data.store import atomic_write_bytes

METADATA_NAME = "hapticpose.episode"
MCAP_SUFFIX = ".mcap"

#: Roles a topic map assigns topics to, with the ROS 2 types each role accepts.
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "haptic": (msgs.HAPTIC_SAMPLE,),
    "joint_states": (msgs.JOINT_STATE,),
    "truth": (msgs.POSE_STAMPED, msgs.POSE_WITH_COVARIANCE_STAMPED),
    "estimate": (msgs.POSE_WITH_COVARIANCE_STAMPED,),
}


@dataclass(frozen=True)
class TopicMap:
    """Which topics of a bag hold which part of an episode (``hapticpose data convert --topics``).

    Attributes:
        haptic: `HapticSample` topic (q, loads, forces, action); when present it defines the rows.
        joint_states: `JointState` topic (q from position ÷ the joint scale, loads from effort);
            defines the rows when there is no haptic topic (forces and action are then 0).
        truth: `PoseStamped` / `PoseWithCovarianceStamped` topic of the true pose (matched to the
            rows by stamp).
        joint_names: the two `JointState` names of actuator 1 and 2, in that order.
        joint_rad_per_unit: (2,) radians per normalised actuator unit, used when the file's
            metadata does not give it.
        object: object name when the file's metadata does not give it.
    """

    haptic: str | None = "/hapticpose/haptic"
    joint_states: str | None = "/hapticpose/joint_states"
    truth: str | None = "/hapticpose/truth"
    joint_names: tuple[str, str] = msgs.JOINT_NAMES
    joint_rad_per_unit: tuple[float, float] | None = None
    object: str = "unknown"

    @classmethod
    def from_json(cls, path: str | Path) -> TopicMap:
        """Read a topic map JSON (keys as the attributes; ``null`` drops a role).

        Raises:
            DatasetError: unreadable file, unknown key, or a value of the wrong kind.
        """
        p = Path(path)
        try:
            raw = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"cannot read topic map ({exc})", path=str(p)) from None
        if not isinstance(raw, dict):
            raise DatasetError("topic map must be a JSON object", path=str(p))
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(raw) - known)
        if bad:
            raise DatasetError(f"unknown topic map key(s) {', '.join(bad)}; valid: "
                               f"{', '.join(sorted(known))}", path=str(p))
        for key in ("haptic", "joint_states", "truth"):
            if key in raw and raw[key] is not None and not isinstance(raw[key], str):
                raise DatasetError(f"topic map {key!r} must be a topic name or null", path=str(p))
        kw: dict[str, Any] = dict(raw)
        for key in ("joint_names", "joint_rad_per_unit"):
            if kw.get(key) is not None:
                if not isinstance(kw[key], list) or len(kw[key]) != 2:
                    raise DatasetError(f"topic map {key!r} must be a list of 2", path=str(p))
                kw[key] = tuple(kw[key])
        return cls(**kw)


@dataclass
class EpisodeMcap:
    """What `read_episode_mcap` found: the episode, and the estimate when the file has one.

    Attributes:
        episode: the `Episode` (rows = the haptic or joint-state messages).
        estimate_time: (N,) s, or ``None``.
        estimate_mean: (N, 3) ``[x_mm, y_mm, θ_rad]``, or ``None``.
        estimate_cov: (N, 3, 3), or ``None``.
        metadata: the file's ``hapticpose.episode`` record (empty for other tools' files).
    """

    episode: Episode
    estimate_time: np.ndarray | None = None
    estimate_mean: np.ndarray | None = None
    estimate_cov: np.ndarray | None = None
    metadata: dict[str, str] = field(default_factory=dict)


def joint_rad_per_unit_checked(value: Any) -> np.ndarray:
    """(2,) positive, finite radians per normalised unit; `ValueError` otherwise."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (2,) or not np.isfinite(arr).all() or (arr <= 0).any():
        raise ValueError(f"joint_rad_per_unit must be 2 positive numbers, got {value!r}")
    return arr


def episode_mcap_bytes(episode: Episode, joint_rad_per_unit: Any,
                       estimate: tuple[np.ndarray, np.ndarray] | None = None,
                       extra_metadata: Mapping[str, str] | None = None) -> bytes:
    """Serialise one episode (and its estimate) to MCAP bytes (module docstring: topics).

    Args:
        episode: the episode; its ``time`` stamps every message.
        joint_rad_per_unit: (2,) radians per normalised actuator unit (joint positions).
        estimate: ``(mean (T, 3) [x_mm, y_mm, θ_rad], cov (T, 3, 3))`` row-aligned with the
            episode, or ``None``.
        extra_metadata: more string pairs for the metadata record (e.g. the estimator).

    Returns:
        The bytes of a complete MCAP file.
    """
    from mcap.writer import CompressionType, Writer

    scale = joint_rad_per_unit_checked(joint_rad_per_unit)
    n = len(episode)
    sec, nsec, log_ns = msgs.stamps(episode.time)
    stamp = {"sec": sec, "nanosec": nsec}
    feats = episode.features
    encoded: dict[str, np.ndarray] = {}
    if estimate is not None:
        mean, cov = (np.asarray(a, dtype=np.float64) for a in estimate)
        if mean.shape != (n, 3) or cov.shape != (n, 3, 3):
            raise ValueError(f"estimate must be (T, 3) and (T, 3, 3) with T = {n}, got "
                             f"{mean.shape} and {cov.shape}")
        encoded["/hapticpose/estimate"] = msgs.layout(msgs.POSE_WITH_COVARIANCE_STAMPED).encode(
            {**stamp, **msgs.pose_columns(mean), "covariance": msgs.covariance_6x6(cov)}, n)
    if episode.pose is not None:
        encoded["/hapticpose/truth"] = msgs.layout(msgs.POSE_STAMPED).encode(
            {**stamp, **msgs.pose_columns(episode.pose)}, n)
    encoded["/hapticpose/joint_states"] = msgs.layout(msgs.JOINT_STATE).encode(
        {**stamp, "position": feats[:, 0:2] * scale, "effort": feats[:, 2:4]}, n)
    setpoint = episode.setpoint
    width = 0 if setpoint is None else 2
    encoded["/hapticpose/haptic"] = msgs.layout(msgs.HAPTIC_SAMPLE, width).encode(
        {**stamp, "q": feats[:, 0:2], "load": feats[:, 2:4], "force": feats[:, 4:6],
         "action": episode.action, "setpoint": setpoint if width else np.zeros((n, 0))}, n)
    buf = io.BytesIO()
    writer = Writer(buf, compression=CompressionType.ZSTD)
    writer.start(profile="ros2", library="hapticpose")
    channels = {}
    for topic in encoded:
        type_name = msgs.TOPICS[topic]
        schema = writer.register_schema(type_name, "ros2msg", msgs.DEFINITIONS[type_name].encode())
        channels[topic] = writer.register_channel(topic, "cdr", schema)
    order = [(channels[t], rows) for t, rows in encoded.items()]
    times = log_ns.tolist()
    for i in range(n):
        t = times[i]
        for channel, rows in order:
            writer.add_message(channel, t, rows[i].tobytes(), t, i)
    meta = {"name": episode.name, "object": episode.object, "end_reason": episode.end_reason,
            "settings": json.dumps(episode.settings, sort_keys=True),
            "plan": episode.plan or "", "source": episode.source,
            "content_hash": episode.content_hash,
            "joint_rad_per_unit": json.dumps(scale.tolist())}
    meta.update(extra_metadata or {})
    writer.add_metadata(METADATA_NAME, meta)
    writer.finish()
    return buf.getvalue()


def write_episode_mcap(path: str | Path, episode: Episode, joint_rad_per_unit: Any,
                       estimate: tuple[np.ndarray, np.ndarray] | None = None,
                       extra_metadata: Mapping[str, str] | None = None) -> Path:
    """Write `episode_mcap_bytes` to ``path`` atomically (temp file + rename)."""
    p = Path(path)
    atomic_write_bytes(p, episode_mcap_bytes(episode, joint_rad_per_unit, estimate,
                                             extra_metadata))
    return p


def _pose_row(pose: Any) -> list[float]:
    p, q = pose.position, pose.orientation
    yaw = float(msgs.quaternion_yaw(np.array([[q.x, q.y, q.z, q.w]]))[0])
    return [p.x * 1000.0, p.y * 1000.0, yaw]


def read_mcap_metadata(path: str | Path) -> dict[str, str]:
    """The ``hapticpose.episode`` metadata record of an MCAP file (empty when absent)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    try:
        with open(p, "rb") as fh:
            for rec in make_reader(fh).iter_metadata():
                if rec.name == METADATA_NAME:
                    return dict(rec.metadata)
    except (McapError, OSError, ValueError, EOFError) as exc:
        raise DatasetError(f"cannot read MCAP metadata ({type(exc).__name__}: {exc})",
                           path=str(p)) from None
    return {}


def _check_role(role: str, topic: str, type_name: str | None, p: Path) -> None:
    if type_name not in ROLE_TYPES[role]:
        raise DatasetError(f"topic {topic} has type {type_name}; the {role!r} role takes "
                           f"{', '.join(ROLE_TYPES[role])}", path=str(p))


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _collect_mcap(p: Path, by_topic: dict[str, str], got: dict[str, list]) -> None:
    """Decode the wanted topics of an MCAP file with mcap_ros2's decoder into ``got``."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    try:
        with open(p, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for schema, channel, _, msg in reader.iter_decoded_messages(topics=list(by_topic)):
                role = by_topic[channel.topic]
                _check_role(role, channel.topic, schema.name if schema else None, p)
                got[role].append((_stamp_ns(msg), msg))
    except (McapError, OSError, ValueError, EOFError, KeyError, struct_error()) as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"cannot read MCAP ({type(exc).__name__}: {exc})", path=str(p)) \
            from None


def _collect_rosbag(p: Path, by_topic: dict[str, str], got: dict[str, list]) -> None:
    """Read the wanted topics of a ROS 2 bag directory (sqlite3 or MCAP storage) with rosbags.

    Rosbags takes the message definitions from the bag itself.
    """
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise DatasetError("reading a ROS 2 bag directory needs rosbags: pip install -e "
                           "'.[ros]' (or convert its .mcap storage file directly)",
                           path=str(p)) from None
    try:
        with AnyReader([p]) as reader:
            conns = [c for c in reader.connections if c.topic in by_topic]
            for c in conns:
                _check_role(by_topic[c.topic], c.topic, c.msgtype, p)
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                got[by_topic[conn.topic]].append((_stamp_ns(msg), msg))
    except DatasetError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags' errors share no base class
        raise DatasetError(f"cannot read ROS 2 bag ({type(exc).__name__}: {exc})",
                           path=str(p)) from None


def is_rosbag_dir(path: str | Path) -> bool:
    """Whether ``path`` is a ROS 2 bag directory (it holds a ``metadata.yaml``)."""
    return (Path(path) / "metadata.yaml").is_file()


def read_episode_mcap(path: str | Path, topics: TopicMap | None = None) -> EpisodeMcap:
    """Read one episode from an MCAP file with ROS 2 messages, or from a ROS 2 bag directory.

    The messages may be ours or a lab's; a bag directory may have sqlite3 or MCAP storage
    (needs rosbags).

    Rows are the messages of ``topics.haptic`` (or ``topics.joint_states`` when the file has no
    haptic topic), in stamp order; time is re-based to the first row. The truth is matched to
    rows by identical stamps; a file where some rows have no truth message gets no pose.

    Raises:
        DatasetError: unreadable file, no row topic, or messages that do not fit (names the file).
    """
    tm = topics or TopicMap()
    p = Path(path).absolute()
    bag_dir = p.is_dir() and is_rosbag_dir(p)
    if not p.is_file() and not bag_dir:
        raise DatasetError("file does not exist", path=str(p))
    meta = {} if bag_dir else read_mcap_metadata(p)
    wanted = {role: getattr(tm, role) for role in ("haptic", "joint_states", "truth")}
    wanted["estimate"] = "/hapticpose/estimate"
    by_topic = {t: r for r, t in wanted.items() if t}
    got: dict[str, list[tuple[int, Any]]] = {r: [] for r in wanted}
    if bag_dir:
        _collect_rosbag(p, by_topic, got)
    else:
        _collect_mcap(p, by_topic, got)
    for role in got:
        got[role].sort(key=lambda pair: pair[0])
    scale = None
    if meta.get("joint_rad_per_unit"):
        scale = joint_rad_per_unit_checked(json.loads(meta["joint_rad_per_unit"]))
    elif tm.joint_rad_per_unit is not None:
        scale = joint_rad_per_unit_checked(tm.joint_rad_per_unit)
    if got["haptic"]:
        rows = got["haptic"]
        ns = np.array([s for s, _ in rows], dtype=np.int64)
        feats = np.array([[*m.q, *m.load, *m.force] for _, m in rows], dtype=np.float64)
        action = np.array([list(m.action) for _, m in rows], dtype=np.float64)
        sp = [list(m.setpoint) for _, m in rows]
        setpoint = np.array(sp, dtype=np.float64) if all(len(s) == 2 for s in sp) else None
    elif got["joint_states"]:
        if scale is None:
            raise DatasetError("joint states need joint_rad_per_unit (radians per normalised "
                               "unit) in the topic map", path=str(p))
        rows = got["joint_states"]
        ns = np.array([s for s, _ in rows], dtype=np.int64)
        feats = np.zeros((len(rows), 6))
        for i, (_, m) in enumerate(rows):
            idx = _joint_index(m, tm.joint_names, p)
            feats[i, 0:2] = np.asarray(m.position, dtype=np.float64)[idx] / scale
            if len(m.effort) == len(m.name):
                feats[i, 2:4] = np.asarray(m.effort, dtype=np.float64)[idx]
        action = np.zeros((len(rows), 2))
        setpoint = None
    else:
        raise DatasetError(f"no messages on {tm.haptic} or {tm.joint_states} (the topics that "
                           f"define an episode's rows; give --topics MAP.json for other names)",
                           path=str(p))
    pose = None
    if got["truth"]:
        truth = {s: _pose_row(m.pose if not hasattr(m.pose, "covariance") else m.pose.pose)
                 for s, m in got["truth"]}
        if all(int(s) in truth for s in ns):
            pose = np.array([truth[int(s)] for s in ns])
    t = (ns - ns[0]) * 1e-9
    settings = json.loads(meta["settings"]) if meta.get("settings") else {}
    name = meta.get("name") or p.stem
    episode = Episode(name=name, object=meta.get("object") or tm.object, time=t,
                      features=feats, action=action, pose=pose,
                      end_reason=meta.get("end_reason") or "unknown",
                      settings={k: float(v) for k, v in settings.items()}, source=str(p),
                      plan=meta.get("plan") or None, setpoint=setpoint)
    out = EpisodeMcap(episode=episode, metadata=meta)
    if got["estimate"]:
        est = got["estimate"]
        out.estimate_time = (np.array([s for s, _ in est], dtype=np.int64) - ns[0]) * 1e-9
        out.estimate_mean = np.array([_pose_row(m.pose.pose) for _, m in est])
        out.estimate_cov = msgs.covariance_3x3(np.array([list(m.pose.covariance)
                                                         for _, m in est]))
    return out


def _joint_index(msg: Any, names: tuple[str, str], path: Path) -> list[int]:
    try:
        return [list(msg.name).index(n) for n in names]
    except ValueError:
        raise DatasetError(f"joint state names {list(msg.name)} lack {list(names)} (set "
                           f"joint_names in the topic map)", path=str(path)) from None


def struct_error() -> type[Exception]:
    """`struct.error`, raised by the CDR decoder on truncated messages."""
    import struct

    return struct.error


def find_mcap_files(path: str | Path) -> list[Path]:
    """Episode sources at ``path``, sorted.

    The file itself; below a directory, every ROS 2 bag directory (one episode each) and every
    ``*.mcap`` file outside them.
    """
    p = Path(path).absolute()
    if p.is_file() or is_rosbag_dir(p):
        return [p]
    bags = sorted(m.parent for m in p.rglob("metadata.yaml"))
    files = [f for f in p.rglob(f"*{MCAP_SUFFIX}") if not f.name.startswith(".")
             and not any(b in f.parents for b in bags)]
    return sorted(bags + files)


def is_mcap_path(path: str | Path) -> bool:
    """Whether ``path`` is an MCAP file, a ROS 2 bag directory, or a directory holding them."""
    p = Path(path)
    if p.is_file():
        return p.suffix == MCAP_SUFFIX
    return p.is_dir() and (is_rosbag_dir(p) or any(True for _ in p.rglob(f"*{MCAP_SUFFIX}"))
                           or any(True for _ in p.rglob("metadata.yaml")))


def load_bag_episodes(paths: list[str | Path], topics: TopicMap | None = None, *,
                      strict: bool = False) -> Any:
    """Episodes of every MCAP file at or below ``paths`` (one file = one episode).

    Args:
        paths: MCAP files, or directories (ROS 2 bag directories in MCAP storage) searched
            recursively.
        topics: the topic map (default: the topics ``hapticpose export`` and ``record --rosbag``
            write).
        strict: raise on the first bad file instead of collecting it.

    Returns:
        A `hapticpose.data.loader.LoadResult` (duplicates by content skipped).

    Raises:
        DatasetError: a path holds no MCAP file; with ``strict``, any bad file.
    """
    from hapticpose.data.loader import LoadResult

    files: list[Path] = []
    for raw in paths:
        found = find_mcap_files(raw)
        if not found:
            raise DatasetError(f"no *{MCAP_SUFFIX} files here", path=str(Path(raw).absolute()))
        files.extend(found)
    result = LoadResult(files=len(files))
    for f in dict.fromkeys(files):
        try:
            ep = read_episode_mcap(f, topics).episode
        except DatasetError as exc:
            if strict:
                raise
            result.errors.append(exc)
            continue
        result.add(ep)
    return result
