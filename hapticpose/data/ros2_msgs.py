"""The ROS 2 messages the MCAP export and the recorder write, and a vectorised CDR encoder for them.

Message definitions are the standard ROS 2 (Humble) ones, concatenated with their dependencies in
the ``ros2msg`` schema format MCAP files carry, plus one project type,
``hapticpose_msgs/msg/HapticSample``, whose definition travels in every file as its schema (so
Foxglove and `mcap_ros2` decode it without a ROS installation).

Every message of one topic has the same byte layout (fixed frame id, fixed joint names, arrays of
fixed length), so a whole episode is encoded at once: one uint8 row per message, built from a
template with the numeric columns written in through strided views. `encode_rows` is checked
byte for byte against `mcap_ros2`'s own per-message encoder in the tests.

Units on the wire: metres, radians, seconds (ROS REP 103); the project's mm become m here.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

_SEP = "=" * 80 + "\n"

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_POSE = "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"


def _concat(main: str, deps: list[tuple[str, str]]) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


_HEADER_DEPS = [("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME)]
_POSE_DEPS = [("geometry_msgs/Pose", _POSE), ("geometry_msgs/Point", _POINT),
              ("geometry_msgs/Quaternion", _QUATERNION)]

POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
HAPTIC_SAMPLE = "hapticpose_msgs/msg/HapticSample"

#: The project's message: one synchronised haptic sample and the action applied from it.
HAPTIC_SAMPLE_DEFINITION = """\
# One haptic sample of the two-finger hand (hapticpose), in the published data's units.
std_msgs/Header header
# actuator positions q1, q2: normalised servo positions, 0..1 over the servo's raw range
float64[2] q
# actuator loads L1, L2: servo load units (the two fingers have opposite sign conventions)
float64[2] load
# FlX pad readings F1, F2: ADC counts relative to the episode start (the pad forces)
float64[2] force
# actuator set-point increments applied from this sample, normalised servo units
float64[2] action
# servo set-points, normalised servo units; empty when not recorded
float64[] setpoint
"""

#: ``ros2msg`` schema text of every message type written, by ROS 2 type name.
DEFINITIONS: dict[str, str] = {
    POSE_WITH_COVARIANCE_STAMPED: _concat(
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n",
        _HEADER_DEPS + [("geometry_msgs/PoseWithCovariance",
                         "geometry_msgs/Pose pose\nfloat64[36] covariance\n")] + _POSE_DEPS),
    POSE_STAMPED: _concat("std_msgs/Header header\ngeometry_msgs/Pose pose\n",
                          _HEADER_DEPS + _POSE_DEPS),
    JOINT_STATE: _concat("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                         "float64[] velocity\nfloat64[] effort\n", _HEADER_DEPS),
    HAPTIC_SAMPLE: _concat(HAPTIC_SAMPLE_DEFINITION, _HEADER_DEPS),
}

#: Topic → ROS 2 type, as the exporter and the recorder write them (docs/interop.md).
TOPICS: dict[str, str] = {
    "/hapticpose/estimate": POSE_WITH_COVARIANCE_STAMPED,
    "/hapticpose/truth": POSE_STAMPED,
    "/hapticpose/joint_states": JOINT_STATE,
    "/hapticpose/haptic": HAPTIC_SAMPLE,
}

#: Frame of every pose: the hand's plane, the dataset's own frame (x, y as in the data).
FRAME_ID = "hand"
#: Joint names of `JOINT_STATE`, finger 1 then finger 2.
JOINT_NAMES = ("actuator_1", "actuator_2")
#: Variance written for the unobserved z, roll and pitch of the planar pose (m², rad²): the object
#: is held in the hand's plane, so these are fixed at 0 rather than unknown.
UNOBSERVED_VARIANCE = 0.0
#: Indices of x, y, yaw in the 6-vector (x, y, z, roll, pitch, yaw) of a ROS pose covariance.
COVARIANCE_AXES = (0, 1, 5)

_CDR_LE_HEADER = b"\x00\x01\x00\x00"


@dataclass
class CdrLayout:
    """Byte layout of a message whose every instance has the same size (XCDR1, little endian).

    Built field by field in definition order; alignment is relative to the end of the 4-byte
    encapsulation header, as in ROS 2. Constant fields go into the template, numeric columns are
    recorded as ``(key, offset, dtype, width)``.
    """

    template: bytearray = field(default_factory=lambda: bytearray(_CDR_LE_HEADER))
    columns: list[tuple[str, int, str, int]] = field(default_factory=list)

    def _align(self, size: int) -> None:
        pad = (-(len(self.template) - 4)) % size
        self.template += b"\0" * pad

    def number(self, key: str, dtype: str) -> CdrLayout:
        """A scalar column: ``dtype`` one of ``<i4``, ``<u4``, ``<f8``."""
        return self.array(key, dtype, 1)

    def array(self, key: str, dtype: str, width: int) -> CdrLayout:
        """A fixed-size array column of ``width`` values (also the body of a sequence)."""
        size = np.dtype(dtype).itemsize
        self._align(size)
        self.columns.append((key, len(self.template), dtype, width))
        self.template += b"\0" * (size * width)
        return self

    def sequence(self, key: str, dtype: str, width: int) -> CdrLayout:
        """A variable-length sequence that always holds ``width`` values here."""
        self._align(4)
        self.template += struct.pack("<I", width)
        if width:
            self.array(key, dtype, width)
        return self

    def string(self, text: str) -> CdrLayout:
        """A constant string."""
        self._align(4)
        raw = text.encode() + b"\0"
        self.template += struct.pack("<I", len(raw)) + raw
        return self

    def strings(self, texts: tuple[str, ...]) -> CdrLayout:
        """A constant sequence of strings."""
        self._align(4)
        self.template += struct.pack("<I", len(texts))
        for t in texts:
            self.string(t)
        return self

    def encode(self, values: dict[str, np.ndarray], rows: int) -> np.ndarray:
        """Encode ``rows`` messages.

        Args:
            values: ``{key: (rows, width) or (rows,)}`` for every column of the layout.
            rows: number of messages.

        Returns:
            (rows, message bytes) uint8; row i is the CDR payload of message i.
        """
        out = np.empty((rows, len(self.template)), dtype=np.uint8)
        out[:] = np.frombuffer(bytes(self.template), dtype=np.uint8)
        for key, offset, dtype, width in self.columns:
            size = np.dtype(dtype).itemsize
            col = np.asarray(values[key]).reshape(rows, width)
            out[:, offset:offset + size * width].view(dtype)[:] = col.astype(dtype, copy=False)
        return out


def _header(layout: CdrLayout) -> CdrLayout:
    return layout.number("sec", "<i4").number("nanosec", "<u4").string(FRAME_ID)


def _pose(layout: CdrLayout) -> CdrLayout:
    return layout.array("position", "<f8", 3).array("orientation", "<f8", 4)


def layout(type_name: str, setpoint_width: int = 0) -> CdrLayout:
    """The `CdrLayout` of one message type written here.

    Args:
        type_name: a key of `DEFINITIONS`.
        setpoint_width: length of `HapticSample.setpoint` (0 or 2).
    """
    lay = _header(CdrLayout())
    if type_name == POSE_WITH_COVARIANCE_STAMPED:
        return _pose(lay).array("covariance", "<f8", 36)
    if type_name == POSE_STAMPED:
        return _pose(lay)
    if type_name == JOINT_STATE:
        return (lay.strings(JOINT_NAMES).sequence("position", "<f8", 2)
                .sequence("velocity", "<f8", 0).sequence("effort", "<f8", 2))
    if type_name == HAPTIC_SAMPLE:
        return (lay.array("q", "<f8", 2).array("load", "<f8", 2).array("force", "<f8", 2)
                .array("action", "<f8", 2).sequence("setpoint", "<f8", setpoint_width))
    raise KeyError(f"no layout for message type {type_name!r}")


def stamps(time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split (T,) seconds into ROS ``(sec, nanosec)`` and nanosecond log times.

    Returns:
        ``(sec (T,) int32, nanosec (T,) uint32, log_time_ns (T,) int64)``.
    """
    t = np.asarray(time_s, dtype=np.float64)
    if t.ndim != 1 or not np.isfinite(t).all() or (t < 0).any():
        raise ValueError("time must be a finite, non-negative (T,) array of seconds")
    ns = np.round(t * 1e9).astype(np.int64)
    return (ns // 1_000_000_000).astype(np.int32), (ns % 1_000_000_000).astype(np.uint32), ns


def planar_quaternion(theta_rad: np.ndarray) -> np.ndarray:
    """(T,) rotations θ about z → (T, 4) quaternions ``[qx, qy, qz, qw]``."""
    half = 0.5 * np.asarray(theta_rad, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def quaternion_yaw(quaternion: np.ndarray) -> np.ndarray:
    """(T, 4) ``[qx, qy, qz, qw]`` → (T,) rotation about z, radians in [-π, π]."""
    q = np.asarray(quaternion, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def pose_columns(pose_mm_rad: np.ndarray) -> dict[str, np.ndarray]:
    """(T, 3) ``[x_mm, y_mm, θ_rad]`` → ``position`` (T, 3) m and ``orientation`` (T, 4)."""
    p = np.asarray(pose_mm_rad, dtype=np.float64)
    position = np.zeros((len(p), 3))
    position[:, :2] = p[:, :2] / 1000.0
    return {"position": position, "orientation": planar_quaternion(p[:, 2])}


def covariance_6x6(cov_mm_rad: np.ndarray) -> np.ndarray:
    """(T, 3, 3) covariance of ``[x_mm, y_mm, θ_rad]`` → (T, 36) ROS covariance, row-major.

    Order (x, y, z, roll, pitch, yaw) in m², m·rad and rad²; z, roll and pitch get
    `UNOBSERVED_VARIANCE` on the diagonal and no correlation.
    """
    c = np.asarray(cov_mm_rad, dtype=np.float64)
    scale = np.array([1e-3, 1e-3, 1.0])
    out = np.zeros((len(c), 6, 6))
    for k in (2, 3, 4):
        out[:, k, k] = UNOBSERVED_VARIANCE
    ax = np.array(COVARIANCE_AXES)
    out[:, ax[:, None], ax[None, :]] = c * scale[:, None] * scale[None, :]
    return out.reshape(len(c), 36)


def covariance_3x3(cov36: np.ndarray) -> np.ndarray:
    """Inverse of `covariance_6x6`: (T, 36) → (T, 3, 3) in mm², mm·rad, rad²."""
    c = np.asarray(cov36, dtype=np.float64).reshape(-1, 6, 6)
    ax = np.array(COVARIANCE_AXES)
    scale = np.array([1e3, 1e3, 1.0])
    return c[:, ax[:, None], ax[None, :]] * scale[:, None] * scale[None, :]
