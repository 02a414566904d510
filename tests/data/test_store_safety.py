"""The episode store against hostile or careless files: manifests that point outside the store,
of a wrong shape, fuzzed; clashing names; npz members that inflate or lie about their size."""

from __future__ import annotations

import copy
import io
import json
import os
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hapticpose.cli import main
from hapticpose.data import DatasetError, EpisodeStore, load_episodes, read_episode_file
from hapticpose.data.store import episode_to_npz_bytes
from tests.data.fakes import published_payload, write_published
from tests.models.synth import synthetic_episodes


@pytest.fixture
def store(tmp_path):
    root = tmp_path / "store"
    EpisodeStore(root).write(synthetic_episodes(n=3, rows=10, seed=1))
    return root


def _rewrite(root, edit):
    mp = root / "manifest.json"
    m = json.loads(mp.read_text())
    edit(m)
    mp.write_text(json.dumps(m))


@pytest.mark.parametrize("bad", ["../../elsewhere/x.npz", "/etc/passwd.npz", "episodes/../../x.npz",
                                 "episodes//x.npz", "./episodes/x.npz", "C:/x.npz",
                                 "episodes\\x.npz", "~/x.npz", "episodes/x.txt", ""])
def test_entries_outside_the_store_are_refused(store, bad):
    _rewrite(store, lambda m: m["episodes"][1].update(file=bad))
    with pytest.raises(DatasetError) as info:
        load_episodes(store)
    msg = str(info.value)
    assert str(store / "manifest.json") in msg and "episodes[1].file" in msg


def test_no_existence_oracle_for_files_outside(tmp_path, store):
    """An entry naming an existing and a missing outside file gives the same refusal."""
    outside = tmp_path / "secret.npz"
    outside.write_bytes(b"x")
    messages = []
    for target in ("../secret.npz", "../missing.npz"):
        _rewrite(store, lambda m, t=target: m["episodes"][0].update(file=t))
        with pytest.raises(DatasetError) as info:
            load_episodes(store)
        messages.append(str(info.value).replace(target, "T"))
    assert messages[0] == messages[1]


def test_symlink_escapes_are_refused(tmp_path, store):
    outside = tmp_path / "outside"
    outside.mkdir()
    for i, target in enumerate((outside / "real.npz", outside / "missing.npz")):
        if i == 0:
            target.write_bytes(episode_to_npz_bytes(synthetic_episodes(n=1, rows=5)[0]))
        link = store / "episodes" / f"link{i}.npz"
        link.symlink_to(target)
        _rewrite(store, lambda m, n=link.name: m["episodes"][0].update(file=f"episodes/{n}"))
        with pytest.raises(DatasetError, match="resolves outside the store"):
            load_episodes(store)
    # A symlink that stays inside the store is fine.
    first = sorted((store / "episodes").glob("synth*.npz"))[0]
    (store / "episodes" / "inside.npz").symlink_to(first)
    _rewrite(store, lambda m: m["episodes"][0].update(file="episodes/inside.npz"))
    assert len(load_episodes(store).episodes) >= 1


@pytest.mark.parametrize("edit, key", [
    (lambda m: m.update(episodes="all"), "episodes"),
    (lambda m: m["episodes"][2].pop("file"), "episodes[2].file"),
    (lambda m: m["episodes"][0].update(rows="many"), "episodes[0].rows"),
    (lambda m: m["episodes"][0].update(rows=0), "episodes[0].rows"),
    (lambda m: m["episodes"][1].update(end_reason="exploded"), "episodes[1].end_reason"),
    (lambda m: m["episodes"][1].update(settings=[1, 2]), "episodes[1].settings"),
    (lambda m: m.update(version="1"), "version"),
    (lambda m: m["episodes"].append(dict(m["episodes"][0])), "episodes"),
])
def test_wrong_shapes_name_the_file_and_key(store, edit, key, capsys):
    _rewrite(store, edit)
    assert main(["data", "info", str(store)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(store / "manifest.json") in err[0] and f"key {key}" in err[0]


def test_newer_version_and_foreign_format(store):
    _rewrite(store, lambda m: m.update(version=99))
    with pytest.raises(DatasetError, match="newer"):
        EpisodeStore(store).files()
    _rewrite(store, lambda m: m.update(format="other"))
    assert not EpisodeStore.is_store(store)


_VALID = None


def _valid_manifest():
    global _VALID
    if _VALID is None:
        from hapticpose.data.store import STORE_FORMAT

        _VALID = {"format": STORE_FORMAT, "version": 1, "episodes": [
            {"file": "episodes/a.npz", "name": "a", "object": "o", "rows": 3,
             "end_reason": "drop", "settings": {"k": 1.0}, "plan": None}]}
    return copy.deepcopy(_VALID)


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True)
                     | st.text(max_size=12),
                     lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c,
                                                                          max_size=4),
                     max_leaves=12)
_KEYS = ["format", "version", "episodes", "file", "name", "object", "rows", "end_reason",
         "settings", "plan", "content_hash", "source"]


def _check_manifest_text(tmp_path_factory, text: bytes) -> None:
    from hapticpose.data.manifest import parse_manifest

    try:
        m = parse_manifest(text, "/fuzz/manifest.json")
    except DatasetError as exc:
        assert str(exc).startswith("/fuzz/manifest.json: ")
        assert "\n" not in str(exc)
        return
    for e in m.episodes:  # whatever validates is a relative path with no way out
        assert not e.file.startswith("/") and ".." not in e.file.split("/")


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                     HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(_KEYS), _json), max_size=4), st.booleans())
@example(edits=[("settings", {"\n": None})], in_entry=True)     # a key that breaks the line
def test_fuzz_mutated_manifest(tmp_path_factory, edits, in_entry):
    m = _valid_manifest()
    for key, value in edits:
        (m["episodes"][0] if in_entry else m)[key] = value
    _check_manifest_text(tmp_path_factory, json.dumps(m).encode())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                     HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300) | _json.map(lambda v: json.dumps(v).encode()))
def test_fuzz_arbitrary_manifest_bytes(tmp_path_factory, data):
    _check_manifest_text(tmp_path_factory, data)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                    HealthCheck.function_scoped_fixture])
@given(st.lists(st.sampled_from(list("ab./\\~:_-x") + ["..", "episodes/", ".npz", "/"]),
                max_size=12).map("".join))
def test_fuzz_entry_paths_stay_inside(tmp_path, file):
    """On a real store: a fuzzed entry path either reads an episode inside it or is refused."""
    root = tmp_path / "s"
    if not root.exists():
        EpisodeStore(root).write(synthetic_episodes(n=1, rows=5, seed=2))
    m = json.loads((root / "manifest.json").read_text())
    m["episodes"][0]["file"] = file
    (root / "manifest.json").write_text(json.dumps(m))
    try:
        paths = EpisodeStore(root).files()
    except DatasetError:
        return
    assert all(p.resolve().is_relative_to(root.resolve()) for p in paths)


def test_convert_keeps_episodes_whose_sanitised_names_clash(tmp_path, capsys):
    for i, name in enumerate(("states a", "states_a", "states+a")):
        write_published(tmp_path / "src", "cyl30", 1, name, published_payload(rows=8, seed=i))
    out = tmp_path / "out"
    assert main(["data", "convert", str(tmp_path / "src"), "--out", str(out)]) == 0
    assert "wrote 3 episodes" in capsys.readouterr().err
    assert len(list((out / "episodes").glob("*.npz"))) == 3
    back = load_episodes(out).episodes
    assert sorted(e.name for e in back) == ["cyl30/plan1/states a", "cyl30/plan1/states+a",
                                            "cyl30/plan1/states_a"]
    # Converting again replaces them (same names, same content): still three files.
    assert main(["data", "convert", str(tmp_path / "src"), "--out", str(out)]) == 0
    assert (len(list((out / "episodes").glob("*.npz"))) == 3
            and len(load_episodes(out).episodes) == 3)


def test_rewriting_a_name_with_new_content_removes_the_old_file(tmp_path):
    root = tmp_path / "s"
    a, b = synthetic_episodes(n=2, rows=6, seed=4)
    EpisodeStore(root).write([a])
    renamed = type(b)(name=a.name, object=b.object, time=b.time, features=b.features,
                      action=b.action, pose=b.pose)
    EpisodeStore(root).write([renamed])
    assert len(list((root / "episodes").glob("*.npz"))) == 1
    (back,) = EpisodeStore(root).load()
    np.testing.assert_array_equal(back.features, b.features)


def _npz(members: dict[str, np.ndarray], compression=zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=compression) as zf:
        for k, v in members.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, v, allow_pickle=False)
            zf.writestr(f"{k}.npy", b.getvalue())
    return buf.getvalue()


def test_deflated_npz_that_inflates_past_the_limit_is_refused_unread(tmp_path, monkeypatch):
    import hapticpose.data.store as store_mod

    monkeypatch.setattr(store_mod, "MAX_DECOMPRESSED_BYTES", 2**20)
    bomb = tmp_path / "bomb.npz"
    bomb.write_bytes(_npz({"table": np.zeros((40_000, 12)),
                           "metadata_json": np.array(json.dumps({"name": "b"}))}))
    assert bomb.stat().st_size < 20_000  # 3.8 MB of zeros in a few KB
    with pytest.raises(DatasetError, match="inflates to 4 MiB, more than the limit") as info:
        read_episode_file(bomb)
    assert str(bomb) in str(info.value)


def test_npy_header_larger_than_its_data_is_refused(tmp_path):
    ep = synthetic_episodes(n=1, rows=5)[0]
    good = episode_to_npz_bytes(ep)
    # Re-pack deflated (the zip path), with the table's header claiming 10^12 rows.
    with zipfile.ZipFile(io.BytesIO(good)) as zf:
        table = zf.read("table.npy")
        meta = zf.read("metadata_json.npy")
    lying = table.replace(b"(5, 12)", b"(1000000000000, 12)")
    assert lying != table
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("table.npy", lying)
        zf.writestr("metadata_json.npy", meta)
    path = tmp_path / "lie.npz"
    path.write_bytes(buf.getvalue())
    with pytest.raises(DatasetError, match="do not match"):
        read_episode_file(path)


def test_npz_from_another_tool_still_reads(tmp_path):
    ep = synthetic_episodes(n=1, rows=5)[0]
    with zipfile.ZipFile(io.BytesIO(episode_to_npz_bytes(ep))) as zf:
        members = {n.removesuffix(".npy"): np.load(io.BytesIO(zf.read(n)), allow_pickle=False)
                   for n in zf.namelist()}
    path = tmp_path / "other.npz"
    path.write_bytes(_npz(members))
    back = read_episode_file(path)
    np.testing.assert_array_equal(back.features, ep.features)


@pytest.mark.parametrize("meta, key", [
    ({"object": "o", "columns": [["time", 1]]}, "name"),
    ({"name": 3, "object": "o", "columns": [["time", 1]]}, "name"),
    ({"name": "n", "object": "o", "columns": "time"}, "columns"),
    ({"name": "n", "object": "o", "columns": [["time", 1]], "end_reason": 5}, "end_reason"),
])
def test_episode_metadata_errors_name_the_key(tmp_path, meta, key):
    path = tmp_path / "m.npz"
    path.write_bytes(_npz({"table": np.zeros((3, 1)), "metadata_json": np.array(json.dumps(meta))},
                          compression=zipfile.ZIP_STORED))
    with pytest.raises(DatasetError, match=f"key {key}") as info:
        read_episode_file(path)
    assert str(path) in str(info.value)


def test_too_many_rows_in_a_store_file(tmp_path, monkeypatch):
    import hapticpose.data.store as store_mod

    path = tmp_path / "e.npz"
    path.write_bytes(episode_to_npz_bytes(synthetic_episodes(n=1, rows=12)[0]))
    monkeypatch.setattr(store_mod, "MAX_ROWS", 10)
    with pytest.raises(DatasetError, match="12 rows, more than the limit of 10"):
        read_episode_file(path)


def test_stored_member_with_an_overflowing_shape_is_refused(tmp_path):
    """A stored (uncompressed) member whose header multiplies out past int64 and has no data."""
    ep = synthetic_episodes(n=1, rows=5)[0]
    with zipfile.ZipFile(io.BytesIO(episode_to_npz_bytes(ep))) as zf:
        meta = zf.read("metadata_json.npy")
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296), }"
    header += b" " * (-(len(header) + 11) % 64) + b"\n"
    table = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("table.npy", table)
        zf.writestr("metadata_json.npy", meta)
    path = tmp_path / "overflow.npz"
    path.write_bytes(buf.getvalue())
    with pytest.raises(DatasetError, match="do not match"):
        read_episode_file(path)


def _damaged_stored_npz(kind: str) -> bytes:
    good = episode_to_npz_bytes(synthetic_episodes(n=1, rows=5)[0])
    if kind == "short_local_header":  # the zip magic, then fewer bytes than a local header
        return b"PK\x03\x04garbage"
    if kind == "odd_item_size":  # a header whose item size does not divide the data
        return good.replace(b"'descr': '<f8'", b"'descr': '<f3'", 1)
    assert kind == "encrypted"  # a deflated archive, flag bit 0 (encrypted) in every header
    with zipfile.ZipFile(io.BytesIO(good)) as zf:
        data = bytearray(_npz({n.removesuffix(".npy"): np.load(io.BytesIO(zf.read(n)))
                               for n in zf.namelist()}))
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        pos = data.find(sig)
        while pos >= 0:
            data[pos + off] |= 0x01
            pos = data.find(sig, pos + 4)
    return bytes(data)


@pytest.mark.parametrize("kind", ["short_local_header", "odd_item_size", "encrypted"])
def test_damaged_stored_npz_is_a_dataset_error(tmp_path, kind, capsys):
    path = tmp_path / "damaged.npz"
    path.write_bytes(_damaged_stored_npz(kind))
    with pytest.raises(DatasetError) as info:
        read_episode_file(path)
    assert str(path) in str(info.value)
    assert main(["data", "info", "--strict", str(path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hapticpose: error: ") and str(path) in err[0]


def test_a_write_that_fails_part_way_leaves_a_store_to_write_into_again(tmp_path, monkeypatch):
    """A full disk after the first episode file: the folder is still a store (not a folder of
    files the next `data convert --out` would refuse), and writing again completes it."""
    import errno

    from hapticpose.data import OutputWriteError, check_output
    from hapticpose.data import store as store_module
    from tests.models.synth import synthetic_episodes

    eps = synthetic_episodes(n=3, rows=10, seed=5)
    real = store_module.write_episode_file
    calls = []

    def full_disk_after_one(path, ep):
        calls.append(path)
        if len(calls) > 1:
            raise OutputWriteError(path, os.strerror(errno.ENOSPC))
        return real(path, ep)

    monkeypatch.setattr(store_module, "write_episode_file", full_disk_after_one)
    store = EpisodeStore(tmp_path / "s")
    with pytest.raises(OutputWriteError):
        store.write(eps)
    assert EpisodeStore.is_store(tmp_path / "s")
    check_output(tmp_path / "s", kind="store")        # the rerun's output check passes
    monkeypatch.setattr(store_module, "write_episode_file", real)
    store.write(eps)
    assert [e.name for e in store.load()] == [e.name for e in eps]
    assert len(list((tmp_path / "s" / "episodes").iterdir())) == 3   # the first file reused
