"""The vectorised CDR encoder agrees byte for byte with mcap_ros2's per-message encoder."""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.data import ros2_msgs as msgs


def _reference(type_name: str):  # noqa: ANN202
    from mcap_ros2._dynamic import serialize_dynamic

    return serialize_dynamic(type_name, msgs.DEFINITIONS[type_name])[type_name]


def _header(sec, nsec):  # noqa: ANN001, ANN202
    return {"stamp": {"sec": int(sec), "nanosec": int(nsec)}, "frame_id": msgs.FRAME_ID}


def _pose(p, q):  # noqa: ANN001, ANN202
    return {"position": dict(zip("xyz", map(float, p), strict=True)),
            "orientation": dict(zip("xyzw", map(float, q), strict=True))}


@pytest.mark.parametrize("type_name", list(msgs.DEFINITIONS))
@pytest.mark.parametrize("setpoint", [0, 2])
def test_encoder_matches_mcap_ros2(type_name, setpoint):
    rng = np.random.default_rng(3)
    n = 5
    sec, nsec, _ = msgs.stamps(np.sort(rng.uniform(0, 100, n)))
    cols = {"sec": sec, "nanosec": nsec, "position": rng.normal(size=(n, 3)),
            "orientation": rng.normal(size=(n, 4)), "covariance": rng.normal(size=(n, 36)),
            "q": rng.normal(size=(n, 2)), "load": rng.normal(size=(n, 2)),
            "force": rng.normal(size=(n, 2)), "action": rng.normal(size=(n, 2)),
            "setpoint": rng.normal(size=(n, setpoint))}
    if type_name == msgs.JOINT_STATE:
        cols["position"] = rng.normal(size=(n, 2))
        cols["effort"] = rng.normal(size=(n, 2))
    rows = msgs.layout(type_name, setpoint).encode(cols, n)
    enc = _reference(type_name)
    for i in range(n):
        h = _header(sec[i], nsec[i])
        if type_name == msgs.POSE_WITH_COVARIANCE_STAMPED:
            m = {"header": h, "pose": {"pose": _pose(cols["position"][i], cols["orientation"][i]),
                                       "covariance": cols["covariance"][i].tolist()}}
        elif type_name == msgs.POSE_STAMPED:
            m = {"header": h, "pose": _pose(cols["position"][i], cols["orientation"][i])}
        elif type_name == msgs.JOINT_STATE:
            m = {"header": h, "name": list(msgs.JOINT_NAMES),
                 "position": cols["position"][i].tolist(), "velocity": [],
                 "effort": cols["effort"][i].tolist()}
        else:
            m = {"header": h, **{k: cols[k][i].tolist()
                                 for k in ("q", "load", "force", "action", "setpoint")}}
        assert rows[i].tobytes() == bytes(enc(m))


def test_covariance_placement_round_trips():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 3, 3))
    c = a @ a.transpose(0, 2, 1)
    c36 = msgs.covariance_6x6(c).reshape(4, 6, 6)
    assert c36[0, 0, 0] == pytest.approx(c[0, 0, 0] * 1e-6)
    assert c36[0, 5, 5] == pytest.approx(c[0, 2, 2])
    assert c36[0, 1, 5] == pytest.approx(c[0, 1, 2] * 1e-3)
    np.testing.assert_allclose(msgs.covariance_3x3(c36.reshape(4, 36)), c, rtol=1e-12)


def test_yaw_round_trips_through_the_quaternion():
    theta = np.linspace(-np.pi + 1e-9, np.pi - 1e-9, 101)
    np.testing.assert_allclose(msgs.quaternion_yaw(msgs.planar_quaternion(theta)), theta,
                               atol=1e-12)


def test_stamps_reject_negative_time():
    with pytest.raises(ValueError):
        msgs.stamps(np.array([-1.0, 0.0]))
