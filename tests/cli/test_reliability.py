"""Commands never write over their inputs or outside their outputs, check outputs before the work,
refuse bad files unless --skip-bad, give one-line errors for bad arguments, and leave nothing
half-written when terminated."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hapticpose.cli import main
from hapticpose.data import EpisodeStore, OutputPathError, check_output, check_outputs
from tests.data.fakes import published_payload, write_published
from tests.models.synth import synthetic_episodes

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A folder with a training store, a held-out store, a model set and one bad pickle."""
    import torch

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("world")
    EpisodeStore(root / "train").write(synthetic_episodes(n=16, rows=30, seed=11))
    EpisodeStore(root / "held").write(synthetic_episodes(n=24, rows=30, seed=12,
                                                         object_name="held"))
    assert main(["train", "--data", str(root / "train"), "--features", "7", "--observation",
                 "mlp", "--members", "1", "--epochs", "1", "--seed", "2",
                 "--out", str(root / "models")]) == 0
    bad = write_published(root / "bad", "cyl30", 1, "truncated", published_payload(rows=8))
    bad.write_bytes(bad.read_bytes()[:50])
    return root


def _snapshot(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _one_line_error(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1, err
    assert err[0].startswith("hapticpose: error:")
    return err[0]


def _first_episode(root: Path) -> Path:
    return sorted((root / "episodes").glob("*.npz"))[0]


# ------------------------------------------------------------------ no writes outside --out
def _commands(w: Path, out: Path) -> dict[str, list[str]]:
    ep = _first_episode(w / "held")
    return {
        "estimate": ["estimate", "--models", str(w / "models"), "--data", str(w / "held"),
                     "--out", str(out / "est.npz")],
        "evaluate": ["evaluate", "--models", str(w / "models"), "--data", str(w / "held"),
                     "--json", str(out / "ev.json"), "--plots", str(out / "plots"),
                     "--plot-episodes", "1"],
        "smooth": ["smooth", str(ep), "--models", str(w / "models"), "--out",
                   str(out / "s.npz"), "--json", str(out / "s.json")],
        "train": ["train", "--data", str(w / "train"), "--features", "7", "--observation",
                  "mlp", "--members", "1", "--epochs", "1", "--out", str(out / "m2")],
        "data convert": ["data", "convert", str(w / "bad"), str(w / "held"), "--skip-bad",
                         "--out", str(out / "conv")],
        "sim collect": ["sim", "collect", "--object", "cyl30", "--episodes", "1",
                        "--max-steps", "10", "--out", str(out / "sim")],
    }


@pytest.mark.parametrize("command", ["estimate", "evaluate", "smooth", "train", "data convert",
                                     "sim collect"])
def test_no_command_writes_outside_its_outputs(world, tmp_path, monkeypatch, command):
    out = world / f"out_{command.replace(' ', '_')}"
    monkeypatch.chdir(world)  # a stray write to the working directory would show up too
    before = _snapshot(world)
    assert main(_commands(world, out)[command]) == 0
    after = _snapshot(world)
    changed = {k for k in before if after.get(k) != before[k]}
    assert not changed, f"{command} changed inputs: {sorted(changed)}"
    new = set(after) - set(before)
    assert new and all(k.startswith(out.name + "/") for k in new), sorted(new)
    assert not [k for k in new if k.endswith(".tmp")]


# ------------------------------------------------------------------ outputs over inputs
def test_estimate_out_naming_an_input_episode_is_refused(world, capsys):
    ep = _first_episode(world / "held")
    before = ep.read_bytes()
    assert main(["estimate", "--models", str(world / "models"), "--data", str(world / "held"),
                 "--out", str(ep)]) == 1
    assert "input episode" in _one_line_error(capsys)
    assert ep.read_bytes() == before
    assert main(["estimate", "--models", str(world / "models"), "--data", str(ep),
                 "--out", str(ep)]) == 1
    assert "one of the command's inputs" in _one_line_error(capsys)
    assert ep.read_bytes() == before


def test_smooth_out_naming_the_model_manifest_is_refused(world, capsys):
    manifest = world / "models" / "manifest.json"
    before = manifest.read_bytes()
    assert main(["smooth", str(_first_episode(world / "held")), "--models",
                 str(world / "models"), "--out", str(manifest)]) == 1
    assert "model set" in _one_line_error(capsys)
    assert manifest.read_bytes() == before


def test_train_out_holding_its_data_is_refused(world, capsys):
    assert main(["train", "--data", str(world / "train"), "--out", str(world)]) == 1
    assert "not a model set" in _one_line_error(capsys)
    assert main(["data", "convert", str(world / "held"), "--out", str(world / "held")]) == 1
    assert "one of the command's inputs" in _one_line_error(capsys)
    assert main(["data", "convert", str(_first_episode(world / "held")), "--out",
                 str(world / "held")]) == 1
    assert "holds the input" in _one_line_error(capsys)


@pytest.mark.parametrize("make, message", [
    (lambda t: str(t / "afile" / "x.npz"), "is not a directory"),
    (lambda t: str(t), "is a directory"),
    (lambda t: "", "is empty"),
    (lambda t: "   ", "is empty"),
])
def test_bad_out_is_found_before_any_work(world, tmp_path, capsys, make, message):
    (tmp_path / "afile").write_text("x")
    t0 = time.perf_counter()
    assert main(["estimate", "--models", str(world / "models"), "--data", str(world / "held"),
                 "--out", make(tmp_path)]) == 1
    assert message in _one_line_error(capsys)
    assert time.perf_counter() - t0 < 2.0  # nothing was loaded or estimated


def test_check_output_kinds(tmp_path):
    (tmp_path / "f").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("x")
    with pytest.raises(OutputPathError, match="is a file, expected a directory"):
        check_output(tmp_path / "f", kind="dir")
    with pytest.raises(OutputPathError, match="not an episode store"):
        check_output(tmp_path / "full", kind="store")
    with pytest.raises(OutputPathError, match="not a model set"):
        check_output(tmp_path / "full", kind="modelset")
    with pytest.raises(OutputPathError, match="holds the input"):
        check_output(tmp_path, kind="dir", inputs=[tmp_path / "full" / "mine.txt"])
    assert check_output(tmp_path / "new" / "deeper" / "x.npz") == tmp_path / "new" / "deeper" / \
        "x.npz"
    (tmp_path / "link").symlink_to(tmp_path / "f")
    with pytest.raises(OutputPathError, match="inputs"):
        check_output(tmp_path / "link", inputs=[tmp_path / "f"])


def test_same_output_twice_is_refused(world, tmp_path, capsys):
    same = str(tmp_path / "s.npz")
    assert main(["smooth", str(_first_episode(world / "held")), "--models",
                 str(world / "models"), "--out", same, "--json", same]) == 1
    assert "both name" in _one_line_error(capsys)


@pytest.mark.parametrize("command", ["calibrate", "adapt"])
def test_copy_commands_check_their_json_report_before_any_work(world, tmp_path, capsys,
                                                               command):
    """The report calibrate / adapt write after the set: not inside the new set (it would
    replace the set's manifest), not inside the set they read, checked before any work."""
    models = world / "models"
    before = _snapshot(models)
    new = tmp_path / "copy"
    base = [command, "--models", str(models), "--data", str(world / "held"), "--out", str(new)]
    t0 = time.perf_counter()
    assert main(base + ["--json", str(new / "manifest.json")]) == 1
    assert "lies inside the model set --out" in _one_line_error(capsys)
    assert main(base + ["--json", str(models / "report.json")]) == 1
    assert "would write into the model set" in _one_line_error(capsys)
    (tmp_path / "afile").write_text("x")
    assert main(base + ["--json", str(tmp_path / "afile" / "r.json")]) == 1
    assert "is not a directory" in _one_line_error(capsys)
    assert time.perf_counter() - t0 < 5.0  # nothing was loaded or fitted
    assert not new.exists()
    assert _snapshot(models) == before


def test_check_outputs_refuses_a_file_inside_a_model_set_output(tmp_path):
    with pytest.raises(OutputPathError, match="lies inside the model set"):
        check_outputs([("--out", tmp_path / "d", "modelset"),
                       ("--json", tmp_path / "d" / "r.json", "file")])
    with pytest.raises(OutputPathError, match="lies inside the model set"):
        check_outputs([("--json", tmp_path / "d" / "sub" / "r.json", "file"),
                       ("--out", tmp_path / "d", "modelset")])
    # a report beside the plots it describes, bags beside a store's episodes stay allowed
    check_outputs([("--plots", tmp_path / "p", "dir"), ("--json", tmp_path / "p" / "r.json",
                                                        "file")])
    check_outputs([("--out", tmp_path / "s", "store"), ("--rosbag", tmp_path / "s" / "bags",
                                                        "dir")])


@pytest.fixture
def disk_full(monkeypatch):
    """Every fsync fails as on a full disk (the data is only known to be written then)."""
    import errno

    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_full_disk_is_one_line_and_leaves_the_old_file(tmp_path, disk_full):
    from hapticpose.data import OutputWriteError
    from hapticpose.data.store import atomic_write_bytes

    (tmp_path / "f.json").write_text("old")
    with pytest.raises(OutputWriteError, match=r"f\.json: cannot write \(No space left"):
        atomic_write_bytes(tmp_path / "f.json", b"new")
    assert (tmp_path / "f.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]


@pytest.mark.parametrize("command", ["estimate", "evaluate", "train"])
def test_a_full_disk_during_a_command_is_one_line_and_leaves_nothing(world, tmp_path, capsys,
                                                                     disk_full, command):
    out = tmp_path / "out"
    args = _commands(world, out)[command]
    if command == "evaluate":
        args = args[:args.index("--plots")]   # the --json report only
    code = main(args)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    line = err[-1]                         # train prints its progress first
    assert code == 1 and line.startswith("hapticpose: error:"), err
    assert "No space left on device" in line and "Traceback" not in "\n".join(err), err
    target = {"estimate": out / "est.npz", "evaluate": out / "ev.json", "train": out / "m2"}
    assert str(target[command]) in line
    assert not target[command].exists()
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file()]
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]


# ------------------------------------------------------------------ bad files and --skip-bad
@pytest.mark.parametrize("command", ["train", "estimate", "evaluate", "data info",
                                     "data convert"])
def test_bad_files_are_errors_unless_skipped(world, tmp_path, capsys, command):
    bad = sorted((world / "bad").rglob("*.pickle"))[0]
    data = [str(world / "held"), str(world / "bad")]
    args = {
        "train": ["train", "--data", *data, "--features", "7", "--observation", "mlp",
                  "--members", "1", "--epochs", "1", "--out", str(tmp_path / "m")],
        "estimate": ["estimate", "--models", str(world / "models"), "--data", *data,
                     "--out", str(tmp_path / "e.npz")],
        "evaluate": ["evaluate", "--models", str(world / "models"), "--data", *data],
        "data info": ["data", "info", *data],
        "data convert": ["data", "convert", *data, "--out", str(tmp_path / "c")],
    }[command]
    assert main(args) == 1
    line = _one_line_error(capsys)
    assert str(bad) in line and "truncated" in line and "--skip-bad" in line
    assert not list(tmp_path.iterdir())  # nothing written
    assert main([*args, "--skip-bad"]) == 0
    err = capsys.readouterr().err
    assert f"skipped bad file: {bad}" in err.replace("\n", "") and "1 bad file skipped" in err


# ------------------------------------------------------------------ argument ranges
@pytest.mark.parametrize("args, flag", [
    (["train", "--data", "D", "--out", "O", "--epochs", "-5"], "--epochs"),
    (["train", "--data", "D", "--out", "O", "--seed", "-1"], "--seed"),
    (["estimate", "--models", "M", "--data", "D", "--out", "O", "--seed", "x"], "--seed"),
    (["calibrate", "--models", "M", "--data", "D", "--out", "O", "--seed", "-1"], "--seed"),
    (["reach", "--models", "M", "--object", "cyl30", "--controller", "hs", "--goals", "0"],
     "--goals"),
    (["reach", "--models", "M", "--object", "cyl30", "--controller", "hs", "--samples", "-3"],
     "--samples"),
    (["demo", "--epochs", "-1"], "--epochs"),
    (["sim", "collect", "--object", "cyl30", "--episodes", "1", "--out", "O", "--seed", "-2"],
     "--seed"),
    (["estimate", "--models", "M", "--data", "D", "--out", "O", "--jobs", "99999999999"],
     "--jobs"),
    (["evaluate", "--models", "M", "--data", "D", "--jobs", "0"], "--jobs"),
    (["evaluate", "--models", "M", "--data", "D", "--plot-every", "0"], "--plot-every"),
    (["train", "--data", "D", "--out", "O", "--features", "10"], "--features"),
    (["train", "--data", "D", "--out", "O", "--members", "-1"], "--members"),
    (["adapt", "--models", "M", "--data", "D", "--out", "O", "--features", "0"], "--features"),
    (["record", "--config", "H.toml", "--out", "O", "--seed", "-1"], "--seed"),
    (["emulate", "dynamixel", "--seed", "-1", "--duration", "0"], "--seed"),
    (["evaluate", "--models", "M", "--data", "D", "--plot-episodes", "-1"], "--plot-episodes"),
    (["evaluate", "--models", "M", "--data", "D", "--estimators", ","], "--estimators"),
    (["calibrate", "--models", "M", "--data", "D", "--out", "O", "--estimators", " "],
     "--estimators"),
    (["adapt", "--models", "M", "--data", "D", "--out", "O", "--estimators", ",,"],
     "--estimators"),
    (["reach", "--models", "M", "--config", "H.toml", "--goal", "nan", "3"], "--goal"),
    (["reach", "--models", "M", "--config", "H.toml", "--goal", "1", "2", "--first-pose", "0",
      "inf", "0"], "--first-pose"),
    (["smooth", "L", "--models", "M", "--threads-per-job", "-1"], "--threads-per-job"),
])
def test_out_of_range_arguments_are_one_line_errors(tmp_path, monkeypatch, capsys, args, flag):
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    line = _one_line_error(capsys)
    assert f"argument {flag}" in line
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ interrupted work
def _env(**extra) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), **extra}
    return env


def test_sigterm_during_evaluate_plots_keeps_the_json_and_no_partial_png(world, tmp_path):
    js, plots = tmp_path / "ev.json", tmp_path / "plots"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hapticpose", "evaluate", "--models", str(world / "models"),
         "--data", str(world / "held"), "--estimators", "observation", "--json", str(js),
         "--plots", str(plots), "--plot-episodes", "0"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if plots.exists() and list(plots.rglob("*.png")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "evaluate finished before it could be interrupted"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "terminated" in err and "Traceback" not in err
    res = json.loads(js.read_text())  # written before the first plot
    assert set(res["results"]) == {"observation"}
    files = [p for p in plots.rglob("*") if p.is_file()]
    assert files and all(p.suffix == ".png" and p.stat().st_size > 0 for p in files), files


@pytest.mark.parametrize("stop, status", [(KeyboardInterrupt, 130), (ValueError, 1)])
def test_evaluate_stopped_midway_reports_the_episodes_it_finished(world, tmp_path, monkeypatch,
                                                                  capsys, stop, status):
    import hapticpose.estimation.episode_runs as runs

    real, calls = runs.estimate_episode, []

    def stop_at_the_third_episode(task, **kw):
        calls.append(task.estimator)
        if len(calls) == 5:          # two estimators per episode: the third episode's first
            raise stop("stopped")
        return real(task, **kw)

    monkeypatch.setattr(runs, "estimate_episode", stop_at_the_third_episode)
    js = tmp_path / "ev.json"
    assert main(["evaluate", "--models", str(world / "models"), "--data", str(world / "held"),
                 "--estimators", "observation,pf", "--json", str(js)]) == status
    assert calls[:4] == ["observation", "pf", "observation", "pf"]   # episode by episode
    res = json.loads(js.read_text())
    assert res["interrupted"] is True and res["episodes_asked"] == 24
    assert res["episodes"] == 2 and set(res["results"]) == {"observation", "pf"}
    assert res["rows"] == 2 * 30
    assert "stopped after 2 of 24 episodes" in capsys.readouterr().err


def test_estimate_stopped_midway_writes_the_episodes_it_finished(world, tmp_path, monkeypatch,
                                                                 capsys):
    import numpy as np

    import hapticpose.estimation.episode_runs as runs

    real, calls = runs.estimate_episode, []

    def stop_at_the_third_episode(task, **kw):
        calls.append(task.estimator)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(task, **kw)

    monkeypatch.setattr(runs, "estimate_episode", stop_at_the_third_episode)
    out = tmp_path / "est.npz"
    assert main(["estimate", "--models", str(world / "models"), "--data", str(world / "held"),
                 "--estimator", "pf", "--out", str(out)]) == 130
    with np.load(out, allow_pickle=False) as z:
        assert bool(z["interrupted"]) and int(z["episodes_asked"]) == 24
        assert z["source"].shape == (2,) and z["offsets"].tolist() == [0, 30, 60]
        assert z["mean"].shape == (60, 3) and np.isfinite(z["cov"]).all()
    assert "stopped after 2 of 24 episodes" in capsys.readouterr().err
    monkeypatch.setattr(runs, "estimate_episode", real)   # a full run has no such keys
    assert main(["estimate", "--models", str(world / "models"), "--data", str(world / "held"),
                 "--estimator", "observation", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert "interrupted" not in z.files and z["source"].shape == (24,)


def test_sigterm_stops_emulate_and_removes_its_temporary_folder(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "hapticpose", "emulate", "flx"],
                            env=_env(TMPDIR=str(tmp)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(tmp.glob("hapticpose-emu-*")):
            time.sleep(0.05)
        assert list(tmp.glob("hapticpose-emu-*")), "emulator did not start"
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143
    assert not list(tmp.iterdir())


def test_library_configs_check_the_same_ranges(tmp_path):
    from hapticpose.estimation.training import TrainConfig, TrainingError, train

    with pytest.raises(TrainingError, match="epochs must be ≥ 0"):
        train(TrainConfig(data=[str(tmp_path)], out=str(tmp_path / "m"), epochs=-5))
    assert not (tmp_path / "m").exists()


def test_range_types():
    import argparse

    from hapticpose._cli.common import SEED, float_range, int_range

    assert int_range(1, 3)("2") == 2 and SEED("0") == 0
    for bad, parse in (("0", int_range(1, 3)), ("4", int_range(1, 3)), ("x", int_range(0)),
                       (str(2**32), SEED), ("nan", float_range(0.0)), ("inf", float_range(0.0)),
                       ("0", float_range(0.0, open_lo=True)), ("2.5", float_range(0.0, 2.0))):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(bad)
    assert float_range(0.0, open_lo=True)("0.5") == 0.5


def test_errors_stay_one_line_when_a_path_or_a_parser_message_has_a_newline(tmp_path, capsys):
    bad = tmp_path / "a\nb.pickle"
    bad.write_bytes(b"\x80\x02}q\x00(X\x01\x00\x00\x00a")  # a truncated protocol-2 pickle
    for path in (bad, tmp_path / "missing\nfile.pickle"):
        assert main(["data", "info", "--strict", str(path)]) == 1
        line = _one_line_error(capsys)
        assert str(path).replace("\n", "\\n") in line
    # A corrupt pickle whose parser quotes the file's own bytes, newline included.
    quoting = tmp_path / "quoting.pickle"
    quoting.write_bytes(b"\x80\x02FKK\xe9\n.")
    assert main(["data", "info", "--strict", str(quoting)]) == 1
    assert str(quoting) in _one_line_error(capsys)


def test_a_sigterm_swallowed_by_a_finaliser_still_ends_the_command():
    """SIGTERM landing inside a finaliser raises there, where Python only reports it; it must
    be delivered again and end the command (matplotlib's weakref callbacks hit this)."""
    from hapticpose.cli import Terminated, _terminate_unwinds

    class SignalledWhileFinalised:
        def __del__(self) -> None:
            os.kill(os.getpid(), signal.SIGTERM)
            sum(range(1000))        # bytecodes for the handler to run on, inside the finaliser

    reported: list = []
    outer = reported.append
    previous = sys.unraisablehook
    sys.unraisablehook = outer
    try:
        with pytest.raises(Terminated):
            with _terminate_unwinds():
                obj = SignalledWhileFinalised()
                del obj
                deadline = time.monotonic() + 10
                while time.monotonic() < deadline:
                    time.sleep(0.001)
        assert sys.unraisablehook is outer                  # the command's hook is undone
    finally:
        sys.unraisablehook = previous
    assert not reported                                      # nothing left to the outer hook


def test_a_command_ending_before_the_swallowed_sigterm_returns_still_ends_terminated():
    """The re-sent signal is cancelled when the command ends first; the end is `Terminated`,
    and no signal reaches the process after the handlers are restored."""
    from hapticpose.cli import Terminated, _terminate_unwinds

    class SignalledWhileFinalised:
        def __del__(self) -> None:
            os.kill(os.getpid(), signal.SIGTERM)
            sum(range(1000))

    previous = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        with pytest.raises(Terminated):
            with _terminate_unwinds():
                obj = SignalledWhileFinalised()
                del obj                 # swallowed; the command ends at once
    finally:
        sys.unraisablehook = previous
    time.sleep(0.1)                     # a stray SIGTERM now would end this test process
