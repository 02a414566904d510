"""The rig TOML: wrong types, ranges, unknown keys -> one line naming the file and the key;
a hypothesis fuzz suite over documents and raw text (never a traceback)."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hapticpose.cli import main
from hapticpose.drivers.hand_config import (
    HandConfig,
    HandConfigError,
    hand_config_from_dict,
    load_hand_config,
    load_record_table,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "hand.toml"
GOOD = tomllib.loads(EXAMPLE.read_text())


def _with(path: str, value, doc=None):
    """A copy of the example with ``path`` (``bus.ids``) set to ``value`` (``...``: deleted)."""
    d = copy.deepcopy(GOOD if doc is None else doc)
    *parents, last = path.split(".")
    node = d
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    if value is ...:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return d


def test_the_example_is_valid():
    cfg = hand_config_from_dict(GOOD, "hand.toml")
    assert isinstance(cfg, HandConfig) and cfg.load_unit == "percent"
    assert load_record_table(EXAMPLE) == {"episodes": 10, "steps": 300, "seed": 0}


@pytest.mark.parametrize("path, value, key, msg", [
    ("bus.ids", ["a", "b"], "bus.ids[0]", "valid integer"),
    ("bus.protocol", "abc", "bus.protocol", "protocol must be 1 or 2"),
    ("bus.protocol", 3, "bus.protocol", "protocol must be 1 or 2"),
    ("control_period_s", "fast", "control_period_s", "valid number"),
    ("control_period_s", -0.1, "control_period_s", "greater than 0"),
    ("motor_offsets", [0.1], "motor_offsets", "at least 2"),
    ("motor_offsets", [0.1, 0.2, 0.3], "motor_offsets", "at most 2"),
    ("motor_offsets", [0.1, "x"], "motor_offsets[1]", "valid number"),
    ("motor_offsets", [0.1, 1.5], "motor_offsets", r"\[0, 1\]"),
    ("colour", "red", "colour", "unknown key colour .known: object"),
    ("bus.speed", 3, "bus.speed", r"unknown key bus.speed .known: port, protocol"),
    ("fingers.0.colour", 1, "fingers[0].colour", r"unknown key .*known: servo_id"),
    ("record.laps", 1, "record.laps", r"unknown key .*known: episodes"),
    ("fingers.1.direction", 0, "fingers[1].direction", "1 or -1"),
    ("fingers", [{"servo_id": 1}], "fingers", "at least 2"),
    ("bus.ids", [1, 1], "bus.ids", "distinct"),
    ("bus.ids", [1, 300], "bus.ids", "0..252"),
    ("bus.retries", True, "bus.retries", "valid integer"),
    ("bus.models", {"one": "XM430-W350"}, "bus.models", "servo IDs"),
    ("bus.timeout_ms", float("nan"), "bus.timeout_ms", "finite"),
    ("flx.baudrate", 1.5, "flx.baudrate", "valid integer"),
    ("record.episodes", 0, "record.episodes", "greater than or equal to 1"),
    ("bus", "x", "bus", "valid dictionary"),
    ("load_unit", ..., "load_unit", r"missing key load_unit \(the unit of closing_load"),
    ("load_unit", "raw", "load_unit", "'percent' or 'mA'"),
])
def test_bad_key_is_one_line_naming_file_and_key(path, value, key, msg):
    from hapticpose.drivers.rig_config import RigConfigError

    with pytest.raises(RigConfigError) as exc:
        hand_config_from_dict(_with(path, value), "rig/hand.toml")
    text = str(exc.value)
    assert "\n" not in text and text.startswith("rig/hand.toml: ")
    assert key in text
    import re

    assert re.search(msg, text), text


@pytest.mark.parametrize("patch, msg", [
    ({"closing_load": 80, "overload_limit": 70}, "closing_load"),
    ({"bus.ids": [3, 4]}, "bus.ids"),
    ({"bus.control_table": "XZ1"}, r"\[bus\]: control_table 'XZ1'"),
    ({"bus.models": {"1": "XQ9"}}, r"\[bus\]: servo 1: unknown model 'XQ9'"),
])
def test_fields_that_do_not_fit_together(patch, msg):
    d = GOOD
    for k, v in patch.items():
        d = _with(k, v, d)
    with pytest.raises(HandConfigError, match=rf"^hand.toml.*{msg}"):
        hand_config_from_dict(d, "hand.toml")


def test_cli_record_with_a_bad_rig_is_one_line(tmp_path, capsys):
    bad = tmp_path / "hand.toml"
    bad.write_text(EXAMPLE.read_text().replace("ids = [1, 2]", 'ids = ["a", "b"]'))
    rc = main(["record", "--config", str(bad), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert str(bad) in err[0] and "bus.ids[0]" in err[0]
    assert not (tmp_path / "out").exists()


def test_unreadable_and_bad_toml(tmp_path):
    p = tmp_path / "h.toml"
    p.write_bytes(b"\xff\xfe[bus")
    with pytest.raises(HandConfigError, match=f"{p}: cannot read"):
        load_hand_config(p)
    p.write_text("[bus\n")
    with pytest.raises(HandConfigError, match=f"{p}: bad TOML"):
        load_hand_config(p)
    with pytest.raises(HandConfigError, match="no such hand config"):
        load_hand_config(tmp_path / "nope.toml")


# ---------------------------------------------------------------- fuzz
def _paths(node, prefix=""):
    if isinstance(node, dict):
        for k, v in node.items():
            p = f"{prefix}.{k}" if prefix else k
            yield p
            yield from _paths(v, p)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            if isinstance(v, dict):
                yield from _paths(v, f"{prefix}.{i}")


PATHS = sorted(_paths(GOOD))
toml_scalars = st.one_of(
    st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.booleans(), st.none())
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(PATHS + ["new_key", "bus.new", "fingers.0.new"]),
                          st.one_of(toml_values, st.just(...))), min_size=1, max_size=4))
def test_fuzz_rig_documents(edits):
    doc = GOOD
    for path, value in edits:
        try:
            doc = _with(path, value, doc)
        except (KeyError, IndexError, TypeError, ValueError):
            continue  # an earlier edit removed or replaced this path's parent
    try:
        cfg = hand_config_from_dict(doc, "fuzz.toml")
    except HandConfigError as exc:
        text = str(exc)
        assert text.startswith("fuzz.toml") and "\n" not in text
        assert "Traceback" not in text
    else:
        assert isinstance(cfg, HandConfig)
        cfg.validate()


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_fuzz_rig_text(tmp_path, blob):
    p = tmp_path / "f.toml"
    p.write_bytes(blob)
    try:
        load_hand_config(p)
    except HandConfigError as exc:
        assert str(exc).startswith(str(p)) and "\n" not in str(exc)


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(EXAMPLE.read_text().splitlines()), st.text(max_size=20))
def test_fuzz_rig_lines(tmp_path, line, junk):
    """The example with one line's value replaced by junk: valid, or one clear line."""
    text = EXAMPLE.read_text()
    if "=" not in line or line.lstrip().startswith("#"):
        return
    key = line.split("=", 1)[0]
    p = tmp_path / "f.toml"
    p.write_text(text.replace(line, f"{key}= {junk}", 1))
    try:
        load_hand_config(p)
    except HandConfigError as exc:
        assert str(exc).startswith(str(p)) and "\n" not in str(exc)
