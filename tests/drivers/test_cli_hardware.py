"""``hapticpose hand probe``, ``record`` and ``emulate`` against the emulators."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hapticpose.cli import main
from hapticpose.data import EpisodeStore


def test_probe_json(dxl, capsys):
    proto = str(int(dxl.protocol))
    rc = main(["hand", "probe", "--port", dxl.path, "--protocol", proto, "--ids", "1,2",
               "--latency-ms", "10", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert set(out) == {"servos", "ms_per_cycle"}
    assert [set(s) for s in out["servos"]] == [{
        "id", "model_number", "model", "position", "load", "load_register", "load_kind",
        "load_percent", "load_ma"}] * 2
    assert out["servos"][1]["model_number"] == dxl.servos[2].table.model_number
    assert out["servos"][1]["model"] == dxl.servos[2].table.name
    assert out["servos"][0]["position"] == 1024


@pytest.mark.parametrize("args, msg", [
    (["--port", "/nonexistent/ttyUSB7"], "cannot open /nonexistent/ttyUSB7"),
    (["--ids", "1,9"], "servo 9 .*no reply to PING"),
    (["--wrong-protocol"], "answers Protocol"),
])
def test_probe_errors(dxl, capsys, args, msg):
    import re

    proto = int(dxl.protocol)
    base = {"--port": dxl.path, "--protocol": str(proto), "--ids": "1,2"}
    if args == ["--wrong-protocol"]:
        base["--protocol"] = "1" if proto == 2 else "2"
        args = []
    for k in range(0, len(args), 2):
        base[args[k]] = args[k + 1]
    argv = ["hand", "probe", "--json", "--latency-ms", "5", "--retries", "1"]
    for k, v in base.items():
        argv += [k, v]
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert len(err) == 1 and re.search(msg, err[0]), err


@pytest.mark.parametrize("baud", ["99999999999999999", "1234", "0", "fast"])
def test_probe_bad_baud_is_a_command_line_error(capsys, baud):
    """Exit 2 like every out-of-range value (docs/reliability.md), before any port is opened."""
    rc = main(["hand", "probe", "--port", "/nonexistent/ttyUSB7", "--ids", "1", "--baud", baud])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "argument --baud" in err[0] and "ttyUSB7" not in err[0], err


def test_record_cli_on_emulated_hand(dxl, flx, tmp_path, capsys):
    from hapticpose._cli.hardware import EmulateConfig, _write_hand_toml

    toml = tmp_path / "hand.toml"
    _write_hand_toml(EmulateConfig("hand", protocol=dxl.protocol, write_config=str(toml)),
                     dxl.path, flx.path)
    text = toml.read_text().replace("latency_timer_ms = 1.0", "latency_timer_ms = 10.0")
    toml.write_text(text.replace("control_period_s = 0.05", "control_period_s = 0.02"))
    out = tmp_path / "store"
    rc = main(["record", "--config", str(toml), "--out", str(out), "--episodes", "2",
               "--steps", "6", "--seed", "3", "--rosbag", str(tmp_path / "bag")])
    assert rc == 0, capsys.readouterr().err
    eps = EpisodeStore(out).load()
    from hapticpose.data.mcap_bag import read_episode_mcap

    bags = sorted((tmp_path / "bag").glob("*.mcap"))
    assert len(bags) == 2 and read_episode_mcap(bags[0]).episode.name == eps[0].name
    assert read_episode_mcap(bags[0]).metadata["joint_rad_per_unit"]
    assert len(eps) == 2 and all(len(e) == 6 for e in eps)
    # Recorded in load counts (the published column's unit): 100 counts, given as percent.
    assert eps[0].settings["closing_load"] == pytest.approx(100.0, rel=1e-3)
    assert 0 < eps[0].settings["motor_offset_1"] < 1
    assert list((out / "sessions").glob("*/session.json"))


def test_record_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus]\nport = 3\n")
    rc = main(["record", "--config", str(bad), "--out", str(tmp_path / "o")])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "key" in err[0], err


@pytest.mark.parametrize("make, message", [
    (lambda t: "", "--out is empty"),
    (lambda t: str(t / "afile"), "is a file, expected a directory"),
    (lambda t: str(t / "afile" / "store"), "is not a directory"),
    (lambda t: str(t / "full"), "not an episode store"),
])
def test_record_checks_out_before_opening_the_hand(tmp_path, capsys, monkeypatch, make,
                                                   message):
    """A bad --out is refused before any port is opened or session file written: the TOML
    names ports that do not exist, so opening the hand would fail with another message."""
    from hapticpose._cli.hardware import EmulateConfig, _write_hand_toml

    toml = tmp_path / "hand.toml"
    _write_hand_toml(EmulateConfig("hand", write_config=str(toml)),
                     str(tmp_path / "no-dxl"), str(tmp_path / "no-flx"))
    (tmp_path / "afile").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("x")
    monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["record", "--config", str(toml), "--out", make(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "no-dxl" not in err[0], err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before   # no sessions/, journal/
    # --rosbag too
    assert main(["record", "--config", str(toml), "--out", str(tmp_path / "new"),
                 "--rosbag", str(tmp_path / "afile")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rosbag" in err[0] and "is a file" in err[0], err
    assert not (tmp_path / "new").exists()
    # and the TOML's session_dir
    toml.write_text(f'session_dir = "{tmp_path / "afile"}"\n' + toml.read_text())
    assert main(["record", "--config", str(toml), "--out", str(tmp_path / "new")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "session_dir" in err[0] and "is a file" in err[0], err
    assert not (tmp_path / "new").exists()


def test_record_into_a_crashed_recording_without_a_store_yet_is_allowed(tmp_path, capsys):
    """A folder with only a journal (a crash before the first episode was stored) is not
    refused as a non-store folder: recording into it again is how it is recovered."""
    from hapticpose._cli.hardware import EmulateConfig, _write_hand_toml

    toml = tmp_path / "hand.toml"
    _write_hand_toml(EmulateConfig("hand", write_config=str(toml)),
                     str(tmp_path / "no-dxl"), str(tmp_path / "no-flx"))
    (tmp_path / "rec" / "journal").mkdir(parents=True)
    (tmp_path / "rec" / "journal" / "x.jsonl").write_text("")
    assert main(["record", "--config", str(toml), "--out", str(tmp_path / "rec")]) == 1
    err = capsys.readouterr().err
    assert "not an episode store" not in err and "no-dxl" in err, err


def test_emulate_prints_paths_and_stops(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "hapticpose", "emulate", "hand", "--link-dir", str(tmp_path),
         "--write-config", str(tmp_path / "h.toml"), "--duration", "0.5"],
        capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert f"{tmp_path}/dxl" in proc.stdout and f"{tmp_path}/flx" in proc.stdout
    assert (tmp_path / "h.toml").exists()
    assert not (tmp_path / "dxl").exists()  # cleaned up on exit


@pytest.mark.parametrize("argv, want", [
    (["dynamixel", "--protocol", "1", "--ids", "3,4"], ["Protocol 1, ids 3,4", "/dxl"]),
    (["dynamixel", "--model", "XM540-W270"], ["Protocol 2", "/dxl"]),
    (["flx", "--rate-hz", "60"], ["flx (60 Hz)", "/flx"]),
])
def test_emulate_each_device(tmp_path, argv, want):
    proc = subprocess.run(
        [sys.executable, "-m", "hapticpose", "emulate", *argv, "--link-dir", str(tmp_path),
         "--duration", "0.3"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    for w in want:
        assert w in proc.stdout


def test_emulate_bad_model(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "hapticpose", "emulate", "dynamixel", "--protocol", "1",
         "--model", "XM430-W350", "--link-dir", str(tmp_path), "--duration", "0.1"],
        capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1
    assert "speaks Protocol 2.0, not 1.0" in proc.stderr


@pytest.mark.parametrize("argv, message", [
    (["--write-config", "{t}/afile/h.toml"], "afile is not a directory"),
    (["--write-config", "{t}/adir"], "is a directory, expected a file name"),
    (["--write-config", ""], "--write-config is empty"),
    (["--link-dir", "{t}/afile"], "is a file, expected a directory"),
])
def test_emulate_bad_output_paths_are_one_line_errors(tmp_path, capsys, argv, message):
    """Checked before any pty is opened: no traceback, no silently ignored option."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    argv = [a.replace("{t}", str(tmp_path)) for a in argv]
    assert main(["emulate", "hand", *argv, "--duration", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hapticpose: error:") and message in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]


def test_emulate_runs_until_ctrl_c(tmp_path):
    import signal
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "hapticpose", "emulate", "flx", "--link-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()  # the path is printed once the pty is up
        assert f"{tmp_path}/flx" in line
        time.sleep(0.3)
        assert proc.poll() is None  # still running
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0
    assert not (tmp_path / "flx").exists()
