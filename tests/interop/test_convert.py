"""`hapticpose data convert` on MCAP files and ROS 2 bags: they come back as the same episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.data import EpisodeStore, load_episodes
from hapticpose.data import ros2_msgs as msgs
from hapticpose.data.errors import DatasetError
from hapticpose.data.mcap_bag import TopicMap, read_episode_mcap


def test_exported_mcap_converts_to_the_same_episodes(estimate_case, tmp_path, capsys):
    npz, episodes, _ = estimate_case
    assert main(["export", str(npz), "--format", "mcap", "--out", str(tmp_path / "bag")]) == 0
    assert main(["data", "convert", str(tmp_path / "bag"), "--out", str(tmp_path / "st")]) == 0, \
        capsys.readouterr().err
    back = {ep.name: ep for ep in EpisodeStore(tmp_path / "st").load()}
    assert len(back) == 3
    for ep in episodes:
        got = back[ep.name]
        assert (got.object, got.end_reason, got.plan) == (ep.object, ep.end_reason, ep.plan)
        assert got.settings == ep.settings
        np.testing.assert_allclose(got.time, ep.time, atol=1e-9)
        np.testing.assert_array_equal(got.features, ep.features)
        np.testing.assert_array_equal(got.action, ep.action)
        if ep.pose is None:
            assert got.pose is None
        else:
            np.testing.assert_allclose(got.pose[:, :2], ep.pose[:, :2], atol=1e-9)
            d = (got.pose[:, 2] - ep.pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
            np.testing.assert_allclose(d, 0.0, atol=1e-12)
        if ep.setpoint is not None:
            np.testing.assert_array_equal(got.setpoint, ep.setpoint)
    # The converted store trains and estimates like any other: it loads through the loader.
    assert len(load_episodes([tmp_path / "st"]).episodes) == 3


def _lab_bag(path, episode, scale, names=("j_right", "j_left")):  # noqa: ANN001
    """A bag as another lab's recorder writes it, through mcap_ros2's own writer."""
    from mcap_ros2.writer import Writer

    t0 = 1_700_000_000_000_000_000  # wall-clock stamps, not from 0
    with open(path, "wb") as fh, Writer(fh) as w:
        js = w.register_msgdef(msgs.JOINT_STATE, msgs.DEFINITIONS[msgs.JOINT_STATE])
        ps = w.register_msgdef(msgs.POSE_STAMPED, msgs.DEFINITIONS[msgs.POSE_STAMPED])
        for t, f, p in zip(episode.time, episode.features, episode.pose, strict=True):
            ns = t0 + int(round(t * 1e9))
            h = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "world"}
            w.write_message("/lab/joints", js, {
                "header": h, "name": list(names), "position": [f[1] * scale, f[0] * scale],
                "velocity": [], "effort": [f[3], f[2]]}, log_time=ns)
            q = msgs.planar_quaternion(np.array([p[2]]))[0]
            w.write_message("/lab/object", ps, {"header": h, "pose": {
                "position": {"x": p[0] / 1000, "y": p[1] / 1000, "z": 0.0},
                "orientation": dict(zip("xyzw", q.tolist(), strict=True))}}, log_time=ns)


def test_a_labs_bag_converts_through_a_topic_map(tmp_path, capsys):
    from tests.interop.conftest import synthetic_episode

    ep = synthetic_episode(25, seed=4)
    _lab_bag(tmp_path / "lab.mcap", ep, 3.0)
    topic_map = {"haptic": None, "joint_states": "/lab/joints", "truth": "/lab/object",
                 "joint_names": ["j_left", "j_right"], "joint_rad_per_unit": [3.0, 3.0],
                 "object": "cyl30"}
    (tmp_path / "map.json").write_text(json.dumps(topic_map))
    assert main(["data", "convert", str(tmp_path / "lab.mcap"), "--out", str(tmp_path / "st"),
                 "--topics", str(tmp_path / "map.json")]) == 0, capsys.readouterr().err
    (got,) = EpisodeStore(tmp_path / "st").load()
    assert got.object == "cyl30" and got.name == "lab"
    np.testing.assert_allclose(got.time, ep.time, atol=1e-9)
    np.testing.assert_allclose(got.features[:, :4], ep.features[:, :4], rtol=1e-12)
    np.testing.assert_array_equal(got.features[:, 4:], 0.0)  # no pad forces in that bag
    np.testing.assert_allclose(got.pose[:, :2], ep.pose[:, :2], atol=1e-9)


def test_bad_bags_and_maps_are_one_line_errors(tmp_path, capsys):
    from tests.interop.conftest import synthetic_episode

    _lab_bag(tmp_path / "lab.mcap", synthetic_episode(5, seed=1), 3.0)
    with pytest.raises(DatasetError, match="no messages on /hapticpose/haptic"):
        read_episode_mcap(tmp_path / "lab.mcap")
    with pytest.raises(DatasetError, match="joint_rad_per_unit"):
        read_episode_mcap(tmp_path / "lab.mcap", TopicMap(haptic=None, joint_states="/lab/joints"))
    with pytest.raises(DatasetError, match="lack"):
        read_episode_mcap(tmp_path / "lab.mcap", TopicMap(haptic=None, joint_states="/lab/joints",
                                                          joint_rad_per_unit=(1.0, 1.0)))
    with pytest.raises(DatasetError, match="role takes"):
        read_episode_mcap(tmp_path / "lab.mcap", TopicMap(haptic="/lab/joints"))
    (tmp_path / "map.json").write_text('{"haptc": "/x"}')
    with pytest.raises(DatasetError, match="unknown topic map key"):
        TopicMap.from_json(tmp_path / "map.json")
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\nnot really")
    rc = main(["data", "convert", str(tmp_path / "junk.mcap"), "--out", str(tmp_path / "o"),
               "--strict"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "junk.mcap" in err and "\n" not in err
    EpisodeStore(tmp_path / "store").write([synthetic_episode(5, seed=2)])
    rc = main(["data", "convert", str(tmp_path / "store"), "--topics", str(tmp_path / "map.json"),
               "--out", str(tmp_path / "o2")])     # a topic map, but no bag to apply it to
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "--topics applies to MCAP" in err and "\n" not in err


def _db3_bag(path, episode):  # noqa: ANN001
    """A ROS 2 bag directory in sqlite3 storage, serialised by rosbags' own CDR encoder."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(msgs.HAPTIC_SAMPLE_DEFINITION, msgs.HAPTIC_SAMPLE))
    T = ts.types
    with Writer(path, version=9) as w:
        hc = w.add_connection("/hapticpose/haptic", msgs.HAPTIC_SAMPLE, typestore=ts)
        tc = w.add_connection("/hapticpose/truth", msgs.POSE_STAMPED, typestore=ts)
        for t, f, a, p in zip(episode.time, episode.features, episode.action, episode.pose,
                              strict=True):
            ns = int(round(t * 1e9)) + 5 * 10**9
            h = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
                sec=ns // 10**9, nanosec=ns % 10**9), frame_id="hand")
            m = T[msgs.HAPTIC_SAMPLE](header=h, q=f[0:2].copy(), load=f[2:4].copy(),
                                      force=f[4:6].copy(), action=a.copy(),
                                      setpoint=np.zeros(0))
            w.write(hc, ns, ts.serialize_cdr(m, msgs.HAPTIC_SAMPLE))
            q = msgs.planar_quaternion(np.array([p[2]]))[0]
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=p[0] / 1000, y=p[1] / 1000, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
            w.write(tc, ns, ts.serialize_cdr(T[msgs.POSE_STAMPED](header=h, pose=pose),
                                             msgs.POSE_STAMPED))


def test_a_sqlite3_ros2_bag_converts(tmp_path, capsys):
    pytest.importorskip("rosbags", reason="the optional 'ros' extra is not installed")
    from tests.interop.conftest import synthetic_episode

    ep = synthetic_episode(15, seed=6)
    _db3_bag(tmp_path / "bags" / "run1", ep)
    assert main(["data", "convert", str(tmp_path / "bags"), "--out", str(tmp_path / "st")]) == 0, \
        capsys.readouterr().err
    (got,) = EpisodeStore(tmp_path / "st").load()
    assert got.name == "run1"
    np.testing.assert_allclose(got.time, ep.time, atol=1e-9)
    np.testing.assert_array_equal(got.features, ep.features)
    np.testing.assert_array_equal(got.action, ep.action)
    np.testing.assert_allclose(got.pose[:, :2], ep.pose[:, :2], atol=1e-9)
