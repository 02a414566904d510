"""The safe loader of the published dataset: counts, safety, and every kind of bad input."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hapticpose.data import (
    DatasetError,
    UnsafePickleError,
    load_episodes,
    read_published_file,
    restricted_loads,
    summarize,
)
from tests.data.fakes import published_payload, write_published


@pytest.mark.realdata
def test_shared_dataset_counts(real_data_dir):
    result = load_episodes(real_data_dir)
    summary = summarize(result)
    assert summary["bad_files"] == 0
    cyl30 = summary["objects"]["cyl30"]
    assert cyl30["files"] == 389
    assert cyl30["episodes"] == 170
    assert cyl30["duplicates_skipped"] == 389 - 170
    assert result.files == sum(o["files"] for o in summary["objects"].values())
    assert len({e.content_hash for e in result.episodes}) == len(result.episodes)
    for ep in result.episodes:
        assert ep.time[0] == 0.0
        assert np.all(np.abs(ep.pose[:, 2]) <= np.pi)
        # Session settings are metadata only, never features.
        assert set(ep.settings) == {"motor_offset_1", "motor_offset_2", "closing_load"}
    by_obj = result.by_object()
    assert {e.object for e in by_obj["cyl30"]} == {"cyl30"}
    assert all(e.plan and e.plan.startswith("plan") for e in result.episodes)


def test_units_and_layout(tmp_path):
    payload = published_payload(rows=12, seed=3)
    path = write_published(tmp_path, "cyl30", 2, "states_a", payload)
    ep = read_published_file(path)
    obs = payload["observation"]
    np.testing.assert_array_equal(ep.pose[:, 0], obs[:, 0] * 1000)
    np.testing.assert_array_equal(ep.pose[:, 1], obs[:, 1] * 1000)
    np.testing.assert_array_equal(ep.features, obs[:, 3:9])
    assert ep.time[0] == 0.0 and np.allclose(np.diff(ep.time), 0.11)
    assert ep.object == "cyl30" and ep.plan == "plan2" and ep.end_reason == "drop"
    assert ep.settings == {"motor_offset_1": 0.12, "motor_offset_2": 0.18, "closing_load": 80.0}


def test_theta_is_wrapped(tmp_path):
    payload = published_payload(rows=10)
    payload["observation"][:, 2] = np.linspace(3.0, 3.4, 10)  # crosses +π
    ep = read_published_file(write_published(tmp_path, "ellipse", 1, "s", payload))
    assert np.all(ep.pose[:, 2] >= -np.pi) and np.all(ep.pose[:, 2] < np.pi)
    assert ep.pose[-1, 2] == pytest.approx(3.4 - 2 * np.pi)


def test_duplicates_skipped_by_content(tmp_path):
    payload = published_payload(rows=8)
    write_published(tmp_path / "a", "cyl30", 1, "s1", payload)
    write_published(tmp_path / "b", "cyl30", 1, "s1", payload)
    write_published(tmp_path / "b", "cyl30", 1, "s2", published_payload(rows=8, seed=9))
    result = load_episodes(tmp_path)
    assert result.files == 3 and len(result.episodes) == 2 and result.duplicates_skipped == 1


class _Evil:
    def __init__(self, target: str):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    payload = published_payload(rows=5)
    payload["reason"] = _Evil(str(marker))
    path = tmp_path / "rollout_plans" / "cyl30" / "plan1" / "transition" / "evil.pickle"
    path.parent.mkdir(parents=True)
    path.write_bytes(pickle.dumps(payload, protocol=2))
    with pytest.raises(UnsafePickleError) as info:
        read_published_file(path)
    assert str(path) in str(info.value) and "system" in str(info.value)
    assert not marker.exists()
    # The summary of a directory with the evil file reports it and does not run it either.
    with pytest.raises(DatasetError, match="posix.system"):
        load_episodes(tmp_path)
    result = load_episodes(tmp_path, skip_bad=True)
    assert len(result.errors) == 1 and not marker.exists()


@pytest.mark.parametrize("mutate, message, row", [
    (lambda b: b[: len(b) // 2], "truncated", None),
    (lambda b: b"this is not a pickle at all", "not a pickle", None),
    (lambda b: b"", "not a pickle", None),
])
def test_corrupt_bytes(tmp_path, mutate, message, row):
    path = write_published(tmp_path, "cyl30", 1, "s", published_payload(rows=30))
    path.write_bytes(mutate(path.read_bytes()))
    with pytest.raises(DatasetError) as info:
        read_published_file(path)
    assert message in str(info.value) and str(path) in str(info.value)


def _bad_payloads():
    base = published_payload(rows=10)
    nan = published_payload(rows=10)
    nan["observation"][4, 0] = np.nan  # the pose: a file problem (a NaN feature is a row one)
    inf = published_payload(rows=10)
    inf["action"][6, 0] = np.inf
    back = published_payload(rows=10)
    back["time"][5, 0] = back["time"][3, 0]
    missing = dict(base)
    del missing["observation"]
    narrow = published_payload(rows=10)
    narrow["observation"] = narrow["observation"][:, :8]
    short = published_payload(rows=10)
    short["action"] = short["action"][:7]
    return [
        (nan, "non-finite", 4), (inf, "non-finite", 6), (back, "not strictly increasing", 5),
        (missing, "missing keys", None), (narrow, "shape", None), (short, "rows", None),
        ([1, 2, 3], "expected a dict", None),
    ]


@pytest.mark.parametrize("payload, message, row", _bad_payloads())
def test_bad_payloads_name_file_and_row(tmp_path, payload, message, row):
    path = tmp_path / "rollout_plans" / "cyl30" / "plan1" / "transition" / "bad.pickle"
    path.parent.mkdir(parents=True)
    path.write_bytes(pickle.dumps(payload, protocol=2))
    with pytest.raises(DatasetError) as info:
        read_published_file(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)
    assert info.value.row == row
    if row is not None:
        assert f"row {row}" in str(info.value)


@pytest.mark.parametrize("column, value, key", [(0, 1e308, "x_m"), (1, -3e306, "y_m")])
def test_a_position_too_large_for_millimetres_is_one_clear_error(tmp_path, column, value, key):
    """Not a numpy overflow warning and a 'non-finite' value the file does not hold."""
    import warnings

    payload = published_payload(rows=8)
    payload["observation"][3, column] = value
    path = write_published(tmp_path, "cyl30", 1, "huge", payload)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DatasetError) as info:
            read_published_file(path)
    assert str(info.value) == (f"{path}, row 3: observation {key} = {value:g} m is out of range "
                               f"(not a finite number of millimetres)")


def test_missing_and_empty_paths(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_episodes(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no episode files"):
        load_episodes(tmp_path / "empty")


def test_some_bad_files_are_reported_good_ones_kept(tmp_path):
    write_published(tmp_path, "cyl30", 1, "good1", published_payload(rows=8, seed=1))
    write_published(tmp_path, "cyl30", 1, "good2", published_payload(rows=9, seed=2))
    bad = write_published(tmp_path, "cyl30", 2, "bad", published_payload(rows=8))
    bad.write_bytes(b"garbage")
    result = load_episodes(tmp_path, skip_bad=True)
    assert len(result.episodes) == 2 and len(result.errors) == 1
    assert str(bad) in str(result.errors[0])
    # By default a bad file is an error naming it.
    with pytest.raises(DatasetError, match="skip-bad") as info:
        load_episodes(tmp_path)
    assert str(bad) in str(info.value) and info.value.path == str(bad)


def test_restricted_loads_allows_numpy_arrays():
    arr = np.arange(6.0).reshape(2, 3)
    out = restricted_loads(pickle.dumps({"a": arr, "b": [1, "x", 2.5]}, protocol=2))
    np.testing.assert_array_equal(out["a"], arr)
    with pytest.raises(UnsafePickleError):
        restricted_loads(pickle.dumps(Path("/tmp"), protocol=2))


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hapticpose", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_data_info_reports_bad_files_and_exits_nonzero(tmp_path):
    write_published(tmp_path, "cyl30", 1, "good", published_payload(rows=8, seed=1))
    bad = write_published(tmp_path, "cyl30", 1, "bad", published_payload(rows=8, seed=2))
    bad.write_bytes(bad.read_bytes()[:40])
    proc = _cli("data", "info", str(tmp_path), "--json", "--skip-bad")
    assert proc.returncode == 0
    import json

    summary = json.loads(proc.stdout)
    assert summary["episodes"] == 1 and summary["bad_files"] == 1
    assert str(bad) in proc.stderr and "truncated" in proc.stderr
    strict = _cli("data", "info", str(tmp_path))
    assert strict.returncode == 1
    lines = [ln for ln in strict.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(bad) in lines[0] and lines[0].startswith("hapticpose: error:")


def test_cli_missing_path_one_line_error(tmp_path):
    proc = _cli("data", "info", str(tmp_path / "missing"))
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "does not exist" in proc.stderr


def test_a_nan_or_inf_feature_row_loads_for_the_estimators_to_gate(tmp_path):
    payload = published_payload(rows=10)
    payload["observation"][4, 7] = np.nan      # F1: a bad ADC read is a row problem
    payload["observation"][6, 3] = np.inf      # q1
    ep = read_published_file(write_published(tmp_path, "cyl30", 1, "s", payload))
    assert np.isnan(ep.features[4, 4]) and np.isinf(ep.features[6, 0])
    assert np.isfinite(ep.pose).all()
