"""`hapticpose export`: TUM and MCAP files read back by readers the project did not write."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.data import ros2_msgs as msgs
from hapticpose.data.episode import wrap_angle
from hapticpose.export import ExportConfig, ExportError, export, joint_rad_per_unit


def parse_tum(path: Path) -> np.ndarray:
    """A plain TUM reader: whitespace-separated ``t x y z qx qy qz qw``, '#' comments."""
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            values = [float(v) for v in line.split()]
            assert len(values) == 8, line
            rows.append(values)
    return np.array(rows)


def yaw_of(qx, qy, qz, qw):  # noqa: ANN001, ANN201 - independent of the exporter's formula
    assert np.allclose(qx, 0) and np.allclose(qy, 0)
    return wrap_angle(2.0 * np.arctan2(qz, qw))


def test_tum_round_trip(estimate_case, tmp_path):
    npz, episodes, arrays = estimate_case
    out = tmp_path / "tum"
    info = export(ExportConfig(str(npz), "tum", str(out)))
    assert info["episodes"] == 3
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["0000_states_a_itr_0.tum", "0000_states_a_itr_0.truth.tum",
                            "0001_states_b_itr_1.tum", "0001_states_b_itr_1.truth.tum",
                            "0002_store_c.tum"])
    off = arrays["offsets"]
    for e, stem in enumerate(["0000_states_a_itr_0", "0001_states_b_itr_1", "0002_store_c"]):
        rows = slice(off[e], off[e + 1])
        tab = parse_tum(out / f"{stem}.tum")
        np.testing.assert_allclose(tab[:, 0], arrays["time"][rows], atol=1e-12)
        np.testing.assert_allclose(tab[:, 1:3] * 1000.0, arrays["mean"][rows, :2], atol=1e-9)
        np.testing.assert_array_equal(tab[:, 3], 0.0)
        np.testing.assert_allclose(np.linalg.norm(tab[:, 4:8], axis=1), 1.0, atol=1e-12)
        d = wrap_angle(yaw_of(*tab[:, 4:8].T) - arrays["mean"][rows, 2])
        np.testing.assert_allclose(d, 0.0, atol=1e-9)
        if episodes[e].pose is not None:
            tr = parse_tum(out / f"{stem}.truth.tum")
            np.testing.assert_allclose(tr[:, 1:3] * 1000.0, episodes[e].pose[:, :2], atol=1e-9)
            d = wrap_angle(yaw_of(*tr[:, 4:8].T) - episodes[e].pose[:, 2])
            np.testing.assert_allclose(d, 0.0, atol=1e-9)


class Decoded:
    def __init__(self, schema, channel, message, ros_msg):  # noqa: ANN001
        self.schema, self.channel, self.ros_msg = schema, channel, ros_msg
        self.log_time_ns = message.log_time


def _read_all(path: Path) -> dict[str, list]:
    """Every message, decoded by the mcap library's ROS 2 decoder, by topic."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    got: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for item in reader.iter_decoded_messages():
            got.setdefault(item.channel.topic, []).append(Decoded(*item))
    return got


def test_mcap_round_trip_with_mcap_ros2_decoder(estimate_case, tmp_path):
    npz, episodes, arrays = estimate_case
    out = tmp_path / "mcap"
    export(ExportConfig(str(npz), "mcap", str(out)))
    scale = joint_rad_per_unit("XM430-W350")[0]
    assert scale == pytest.approx(4095 * 2 * np.pi / 4096)
    off = arrays["offsets"]
    for e, stem in enumerate(["0000_states_a_itr_0", "0001_states_b_itr_1", "0002_store_c"]):
        ep, rows = episodes[e], slice(off[e], off[e + 1])
        got = _read_all(out / f"{stem}.mcap")
        expect = {"/hapticpose/estimate", "/hapticpose/joint_states", "/hapticpose/haptic"}
        if ep.pose is not None:
            expect.add("/hapticpose/truth")
        assert set(got) == expect
        for topic, items in got.items():
            assert items[0].schema.name == msgs.TOPICS[topic]
            assert len(items) == len(ep)
        assert b"float64[2] force" in got["/hapticpose/haptic"][0].schema.data
        est = [m.ros_msg for m in got["/hapticpose/estimate"]]
        t = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in est])
        np.testing.assert_allclose(t, arrays["time"][rows], atol=1e-9)
        np.testing.assert_allclose([m.log_time_ns * 1e-9 for m in got["/hapticpose/estimate"]],
                                   arrays["time"][rows], atol=1e-9)
        assert {m.header.frame_id for m in est} == {"hand"}
        pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y,
                         m.pose.pose.position.z] for m in est])
        np.testing.assert_allclose(pos[:, :2] * 1000.0, arrays["mean"][rows, :2], atol=1e-9)
        np.testing.assert_array_equal(pos[:, 2], 0.0)
        q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y,
                       m.pose.pose.orientation.z, m.pose.pose.orientation.w] for m in est])
        d = wrap_angle(yaw_of(*q.T) - arrays["mean"][rows, 2])
        np.testing.assert_allclose(d, 0.0, atol=1e-9)
        cov = np.array([m.pose.covariance for m in est]).reshape(-1, 6, 6)
        c3 = arrays["cov"][rows]
        np.testing.assert_allclose(cov[:, 0, 0], c3[:, 0, 0] * 1e-6, rtol=1e-12)
        np.testing.assert_allclose(cov[:, 0, 1], c3[:, 0, 1] * 1e-6, rtol=1e-12)
        np.testing.assert_allclose(cov[:, 5, 5], c3[:, 2, 2], rtol=1e-12)
        np.testing.assert_allclose(cov[:, 0, 5], c3[:, 0, 2] * 1e-3, rtol=1e-12)
        np.testing.assert_allclose(cov[:, 5, 1], c3[:, 2, 1] * 1e-3, rtol=1e-12)
        np.testing.assert_array_equal(cov[:, 2:5, :], 0.0)  # z, roll, pitch: fixed by the plane
        js = [m.ros_msg for m in got["/hapticpose/joint_states"]]
        assert list(js[0].name) == ["actuator_1", "actuator_2"]
        np.testing.assert_allclose([m.position for m in js], ep.features[:, 0:2] * scale,
                                   rtol=1e-12)
        np.testing.assert_array_equal([m.effort for m in js], ep.features[:, 2:4])
        hs = [m.ros_msg for m in got["/hapticpose/haptic"]]
        np.testing.assert_array_equal([[*m.q, *m.load, *m.force] for m in hs], ep.features)
        np.testing.assert_array_equal([m.action for m in hs], ep.action)
        if ep.pose is not None:
            tr = [m.ros_msg for m in got["/hapticpose/truth"]]
            np.testing.assert_allclose([[m.pose.position.x * 1000, m.pose.position.y * 1000]
                                        for m in tr], ep.pose[:, :2], atol=1e-9)


def test_smooth_npz_is_accepted(tmp_path, estimate_case):
    _, episodes, arrays = estimate_case
    ep = episodes[0]
    n = len(ep)
    buf = io.BytesIO()
    np.savez(buf, source=np.array(ep.source), time=ep.time, mean=arrays["mean"][:n],
             cov=arrays["cov"][:n], gated=np.zeros(n, bool), truth=ep.pose)
    (tmp_path / "s.npz").write_bytes(buf.getvalue())
    info = export(ExportConfig(str(tmp_path / "s.npz"), "mcap", str(tmp_path / "o")))
    assert [Path(f).name for f in info["files"]] == ["0000_states_a_itr_0.mcap"]
    got = _read_all(tmp_path / "o" / "0000_states_a_itr_0.mcap")
    assert len(got["/hapticpose/estimate"]) == n


def test_missing_source_is_a_one_line_error(estimate_case, tmp_path, capsys):
    npz, episodes, _ = estimate_case
    Path(episodes[1].source).unlink()
    status = main(["export", str(npz), "--format", "mcap", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert status == 1 and "\n" not in err
    assert episodes[1].source in err and "not found" in err
    assert not (tmp_path / "o").exists()  # checked before any work


def test_output_folder_is_checked_before_work(estimate_case, tmp_path, capsys):
    npz, _, _ = estimate_case
    (tmp_path / "file").write_text("x")
    assert main(["export", str(npz), "--format", "tum", "--out", str(tmp_path / "file")]) == 1
    assert "must be a directory" in capsys.readouterr().err
    out = tmp_path / "o"
    assert main(["export", str(npz), "--format", "tum", "--out", str(out)]) == 0
    before = (out / "0000_states_a_itr_0.tum").read_bytes()
    assert main(["export", str(npz), "--format", "tum", "--out", str(out)]) == 1
    assert "exists already" in capsys.readouterr().err
    assert main(["export", str(npz), "--format", "tum", "--out", str(out), "--overwrite"]) == 0
    assert (out / "0000_states_a_itr_0.tum").read_bytes() == before
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left


def test_bad_estimate_file_names_the_key(tmp_path):
    buf = io.BytesIO()
    np.savez(buf, source=np.array(["a"]), time=np.zeros(2), mean=np.zeros((2, 3)))
    (tmp_path / "bad.npz").write_bytes(buf.getvalue())
    with pytest.raises(ExportError, match="no 'cov' array"):
        export(ExportConfig(str(tmp_path / "bad.npz"), "tum", str(tmp_path / "o")))
    buf = io.BytesIO()
    np.savez(buf, source=np.array(["a"]), offsets=np.array([0, 3]), time=np.zeros(2),
             mean=np.zeros((2, 3)), cov=np.zeros((2, 3, 3)))
    (tmp_path / "bad2.npz").write_bytes(buf.getvalue())
    with pytest.raises(ExportError, match="offsets"):
        export(ExportConfig(str(tmp_path / "bad2.npz"), "tum", str(tmp_path / "o")))
