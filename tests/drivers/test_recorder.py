"""Recorder: per-step journal, kill -9 mid-episode loses at most the step in flight, recovery."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from hapticpose.data import Episode, EpisodeStore
from hapticpose.drivers.recorder import (
    EpisodeRecorder,
    RecordConfig,
    RecorderError,
    export_rosbag,
    read_journal,
    record_episodes,
)
from hapticpose.drivers.replay import ReplayHand


def synthetic_episode(rows=40, seed=0) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(name="src", object="cyl30", time=np.arange(rows) * 0.1,
                   features=rng.normal(size=(rows, 6)), action=rng.uniform(-0.01, 0.01, (rows, 2)),
                   pose=rng.normal(size=(rows, 3)), end_reason="drop")


def test_record_writes_store_and_removes_journal(tmp_path):
    src = synthetic_episode()
    eps = record_episodes(ReplayHand(src), RecordConfig(out=str(tmp_path), episodes=2, steps=15,
                                                        fsync=False), "cyl30")
    assert [len(e) for e in eps] == [15, 15]
    stored = EpisodeStore(tmp_path).load()
    assert len(stored) == 2
    np.testing.assert_array_equal(stored[0].features, src.features[:15])
    np.testing.assert_array_equal(stored[0].pose, src.pose[:15])
    assert not list((tmp_path / "journal").glob("*.jsonl"))


def test_episode_end_reason_recorded(tmp_path):
    eps = record_episodes(ReplayHand(synthetic_episode(rows=5)),
                          RecordConfig(out=str(tmp_path), steps=50, fsync=False), "cyl30")
    assert eps[0].end_reason == "drop" and len(eps[0]) == 5


def test_torn_last_line_is_dropped(tmp_path):
    rec = EpisodeRecorder(tmp_path, fsync=False)
    j = rec.begin("ep", "cyl30", {"motor_offset_1": 0.1})
    for k in range(3):
        j.append(0.1 * k, np.full(6, k), np.zeros(2))
    j.abort()
    with open(j.path, "a") as fh:
        fh.write('{"kind": "step", "t": 0.3, "feat')  # the crash cut this line
    header, steps, reason = read_journal(j.path)
    assert len(steps) == 3 and reason is None
    (ep,) = rec.recover()
    assert len(ep) == 3 and ep.end_reason == "unknown" and ep.settings == {"motor_offset_1": 0.1}
    assert rec.leftover_journals() == []


def test_corrupt_middle_line_is_an_error(tmp_path):
    p = tmp_path / "j.jsonl"
    p.write_text('{"kind": "header", "name": "x"}\nnot json\n{"kind": "end", "reason": "ok"}\n')
    with pytest.raises(RecorderError, match="line 2"):
        read_journal(p)


CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from hapticpose.drivers.recorder import EpisodeRecorder
    rec = EpisodeRecorder(sys.argv[1])
    j = rec.begin("crashy", "cyl30", {"closing_load": 100.0})
    for k in range(100000):
        j.append(0.1 * k, np.arange(6) + k, np.array([0.01, -0.01]))
        print(k, flush=True)
        time.sleep(0.002)
""")


def test_kill_9_mid_episode_then_recovery(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        last = -1
        deadline = time.monotonic() + 20
        while last < 25 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line:
                last = int(line)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert last >= 25
    # The child had journalled (and fsync'ed) every step it reported; at most one more followed.
    (ep,) = EpisodeRecorder(tmp_path).recover()
    assert last + 1 <= len(ep) <= last + 2
    np.testing.assert_array_equal(ep.features[:, 0], np.arange(len(ep)))
    assert ep.end_reason == "unknown"
    assert EpisodeStore(tmp_path).load()[0].name == "crashy"
    # A recorder started on the same directory finds nothing left to recover.
    assert EpisodeRecorder(tmp_path).recover() == []


def test_rosbag_export_writes_typed_mcap_that_converts_back(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from hapticpose.data.mcap_bag import read_episode_mcap

    src = synthetic_episode(rows=30)
    cfg = RecordConfig(out=str(tmp_path / "store"), episodes=2, steps=12, fsync=False,
                       rosbag=str(tmp_path / "bag"), joint_rad_per_unit=(1.5, 2.0))
    seen = []
    eps = record_episodes(ReplayHand(src), cfg, "cyl30",
                          on_sample=lambda s, a: seen.append((s.time, a)))
    assert len(seen) == 24
    files = sorted((tmp_path / "bag").iterdir())
    assert [f.name[:5] for f in files] == ["0000_", "0001_"]
    with open(files[0], "rb") as fh:
        items = list(make_reader(fh, decoder_factories=[DecoderFactory()])
                     .iter_decoded_messages())
    types = {c.topic: s.name for s, c, _, _ in items}
    assert types == {"/hapticpose/joint_states": "sensor_msgs/msg/JointState",
                     "/hapticpose/haptic": "hapticpose_msgs/msg/HapticSample",
                     "/hapticpose/truth": "geometry_msgs/msg/PoseStamped"}
    js = [m for _, c, _, m in items if c.topic == "/hapticpose/joint_states"]
    np.testing.assert_allclose([m.position for m in js], eps[0].features[:, :2] * [1.5, 2.0])
    for ep, f in zip(eps, files, strict=True):
        back = read_episode_mcap(f).episode
        assert (back.name, back.object, back.end_reason) == (ep.name, ep.object, ep.end_reason)
        np.testing.assert_allclose(back.time, ep.time, atol=1e-9)
        np.testing.assert_array_equal(back.features, ep.features)
        np.testing.assert_array_equal(back.action, ep.action)
        np.testing.assert_allclose(back.pose[:, :2], ep.pose[:, :2], atol=1e-9)
    with pytest.raises(RecorderError, match="exists"):
        export_rosbag(eps, tmp_path / "bag")


def test_journal_lines_are_json(tmp_path):
    rec = EpisodeRecorder(tmp_path, fsync=False)
    j = rec.begin("e", "cyl30")
    j.append(0.0, np.zeros(6), np.zeros(2))
    j.abort()
    lines = [json.loads(x) for x in j.path.read_text().splitlines()]
    assert [x["kind"] for x in lines] == ["header", "step"]
    j2 = EpisodeRecorder(tmp_path / "b", fsync=False).begin("f", "c")
    with pytest.raises(RecorderError, match="finite"):
        j2.append(0.0, np.full(6, np.nan), np.zeros(2))
    j2.abort()
