"""Model-set format version 3: upgrade from versions 1 and 2, round trip, refusals, fuzz, crash
in save.

The version-1 sets under ``fixtures/v1`` were written by the version-1 code
(``fixtures/make_v1_sets.py``), the version-2 sets under ``fixtures/v2`` by the version-2 code
(``fixtures/make_v2_sets.py``), each with that code's predictions beside them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hapticpose.cli import main
from hapticpose.estimation.learned import setfiles
from hapticpose.estimation.learned.components import ModelFileError
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.upgrade import upgrade
from tests.models.sealing import reseal
from tests.models.synth import synthetic_episodes

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "v1"
NAMES = ("lstm7", "mlp9", "gp5")
#: The episode the fixtures' stored predictions were made on.
EPISODE = synthetic_episodes(n=12, rows=30, seed=11)[-1]


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(p.relative_to(root).as_posix().encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def _predict(models: ModelSet) -> dict[str, np.ndarray]:
    ep = EPISODE
    g = ep.pose[0] if models.feature_set.glance else None
    z, r = models.measure(ep.features, g)
    d, q = models.motion(ep.features, ep.action, g)
    return {"z": z, "r": r, "d": d, "q": q}


def _assert_same(a: dict, b: dict, atol: float = 1e-12) -> None:
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=atol, err_msg=k)


def _assert_as_recorded(recorded: dict, got: dict) -> None:
    """Predictions against ones recorded on another machine: the float32 networks round
    differently on other CPU kernels (AVX2 / AVX-512), by ~1e-7 of each quantity's scale; a
    wrong conversion is off by the order of the values themselves."""
    for k, v in recorded.items():
        scale = float(np.max(np.abs(v))) or 1.0
        np.testing.assert_allclose(got[k], v, rtol=1e-5, atol=1e-5 * scale, err_msg=k)


@pytest.fixture(scope="module")
def v2_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("v2")
    for name in NAMES:
        upgrade(FIXTURES / name, root / name)
    return root


# --- upgrade ----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_upgrade_is_exact_and_leaves_the_source_untouched(tmp_path, name, capsys):
    src = tmp_path / "v1"
    shutil.copytree(FIXTURES / name, src)
    before = _tree_hash(src)
    assert main(["models", "upgrade", str(src), "--out", str(tmp_path / "v2")]) == 0
    assert _tree_hash(src) == before
    with np.load(FIXTURES / "predictions.npz") as old:
        want = {k: old[f"{name}.{k}"] for k in ("z", "r", "d", "q")}
    upgraded = ModelSet.load(tmp_path / "v2")
    _assert_as_recorded(want, _predict(upgraded))
    legacy = ModelSet.load(src)                  # version 1, read-only through the converters
    assert legacy.source_version == 1 and upgraded.source_version == 3
    _assert_same(_predict(upgraded), _predict(legacy))      # on this machine: exactly
    m = json.loads((tmp_path / "v2" / "manifest.json").read_text())
    assert m["version"] == 3 and [(u["from_version"], u["to_version"]) for u in m["upgraded"]] \
        == [(1, 2), (2, 3)]
    assert m["sha256"] == upgraded.sha256 and set(m["files"]) >= {
        "observation/component.json", "critic/weights.safetensors"}
    if name == "gp5":
        assert upgraded.calibration == {"pf": {"likelihood_tail": 0.01}}
        # its free-form version-1 envelope is not one the gate reads: left out, and said so
        assert upgraded.envelope is None and legacy.envelope is None
        assert m["upgraded"][0]["dropped"] == {
            "envelope.json": "envelope: not a hapticpose envelope (format key)"}
        assert "envelope.json left out" in capsys.readouterr().err
        # a verified copy of the upgraded set keeps that history but does not repeat the note
        assert main(["models", "upgrade", str(tmp_path / "v2"), "--out",
                     str(tmp_path / "v3")]) == 0
        assert "left out" not in capsys.readouterr().err
        again = json.loads((tmp_path / "v3" / "manifest.json").read_text())
        assert again["upgraded"][0]["dropped"] == m["upgraded"][0]["dropped"]
    else:
        assert upgraded.calibration is None and upgraded.envelope is None


@pytest.mark.parametrize("name", ("lstm7", "mlp9"))
def test_version_2_members_upgrade_to_batched_weights_exactly(tmp_path, name):
    """A version-2 set (one state dict per member, written by the version-2 code) predicts what
    that code did through Γ, the critic, the transition and the motion prior, torch paths too,
    both upgraded to version 3 and loaded read-only in memory."""
    from safetensors.numpy import load_file

    sys.path.insert(0, str(FIXTURES.parent))
    try:
        from make_v2_sets import predictions
    finally:
        sys.path.pop(0)
    src = FIXTURES.parent / "v2" / name
    before = _tree_hash(src)
    assert main(["models", "upgrade", str(src), "--out", str(tmp_path / "v3")]) == 0
    assert _tree_hash(src) == before
    with np.load(FIXTURES.parent / "v2" / "predictions.npz") as old:
        want = {k.split(".", 1)[1]: old[k] for k in old.files if k.startswith(name + ".")}
    got = [predictions(models, EPISODE)
           for models in (ModelSet.load(tmp_path / "v3"), ModelSet.load(src))]
    _assert_as_recorded(want, got[0])
    _assert_same(got[0], got[1])                              # on this machine: exactly
    comp = json.loads((tmp_path / "v3" / "transition" / "component.json").read_text())
    assert comp["version"] == 3 and comp["layout"] == "batched"
    arrays = load_file(tmp_path / "v3" / "observation" / "weights.safetensors")
    assert arrays["net.head.layers.0.weight"].shape[0] == 2          # (E, in, out)
    assert not any(".members." in k for k in arrays)


def test_version_2_members_with_different_standardisation_are_refused(tmp_path):
    from safetensors.numpy import load_file, save_file

    d = tmp_path / "v2"
    shutil.copytree(FIXTURES.parent / "v2" / "lstm7", d)
    path = d / "transition" / "weights.safetensors"
    arrays = load_file(path)
    arrays["m1.diff_mean"] = arrays["m1.diff_mean"] + 1.0
    save_file(arrays, path)
    m = json.loads((d / "manifest.json").read_text())
    comp = json.loads((d / "transition" / "component.json").read_text())
    comp["weights"]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (d / "transition" / "component.json").write_text(json.dumps(comp))
    reseal(d, m)
    with pytest.raises(ModelFileError, match="diff_mean.*differ"):
        ModelSet.load(d)


def test_upgrade_refuses_to_write_over_its_input(tmp_path, capsys):
    src = tmp_path / "v1"
    shutil.copytree(FIXTURES / "lstm7", src)
    before = _tree_hash(src)
    for out in (src, src / "inner"):
        assert main(["models", "upgrade", str(src), "--out", str(out)]) == 1
        assert "new folder" in capsys.readouterr().err
    assert _tree_hash(src) == before


def test_upgrade_checks_its_out_before_reading_or_fitting(tmp_path, capsys, monkeypatch):
    from hapticpose.estimation import upgrade as upgrade_module

    def read_document(*args, **kwargs):
        raise AssertionError("the source was read before --out was checked")

    monkeypatch.setattr(upgrade_module, "read_document", read_document)
    (tmp_path / "afile").write_text("x")
    for out, message in (("", "--out is empty"), ("  ", "--out is empty"),
                         (str(tmp_path / "afile" / "o"), "is not a directory"),
                         (str(tmp_path / "afile"), "is a file")):
        assert main(["models", "upgrade", str(FIXTURES / "lstm7"), "--out", out,
                     "--envelope-data", str(tmp_path)]) == 1
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err


def test_upgrade_calibrate_data_is_a_clear_hook(tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("hapticpose.estimation.calibration") is not None:
        pytest.skip("the calibration module exists: the hook is wired")
    assert main(["models", "upgrade", str(FIXTURES / "lstm7"), "--out", str(tmp_path / "o"),
                 "--calibrate-data", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "not available" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_upgrade_envelope_data_fits_the_train_role_envelope(tmp_path, capsys):
    from hapticpose.data.store import write_episode_file
    from hapticpose.estimation.envelope import fit_envelope

    src = FIXTURES / "lstm7"
    train_hashes = set(json.loads((src / "manifest.json").read_text())["data"]["roles"]["train"])
    episodes = synthetic_episodes(n=12, rows=30, seed=11)
    data = tmp_path / "data"
    for i, ep in enumerate(episodes):
        write_episode_file(data / f"ep{i:02d}.npz", ep)
    before = _tree_hash(src)
    out = tmp_path / "o"
    assert main(["models", "upgrade", str(src), "--out", str(out), "--envelope-data",
                 str(data)]) == 0
    assert "envelope of" in capsys.readouterr().err
    assert _tree_hash(src) == before
    upgraded = ModelSet.load(out)
    expected = fit_envelope([ep for ep in episodes if ep.content_hash in train_hashes])
    assert expected["info"]["episodes"] == 8       # the 4 episodes outside the role are left out
    assert json.loads(json.dumps(upgraded.envelope)) == json.loads(json.dumps(expected))
    _assert_same(_predict(upgraded), _predict(ModelSet.load(src)))
    other = tmp_path / "other"
    write_episode_file(other / "x.npz", synthetic_episodes(n=1, rows=30, seed=99)[0])
    assert main(["models", "upgrade", str(src), "--out", str(tmp_path / "o2"),
                 "--envelope-data", str(other)]) == 1
    err = capsys.readouterr().err
    assert "none of the set's 8 training episodes" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o2").exists()


def test_v1_with_a_deleted_start_relative_is_refused(tmp_path):
    d = tmp_path / "v1"
    shutil.copytree(FIXTURES / "lstm7", d)
    path = d / "observation" / "component.json"
    comp = json.loads(path.read_text())
    del comp["config"]["start_relative"]      # v1 has no hash over it: caught by consistency
    path.write_text(json.dumps(comp))
    with pytest.raises(ModelFileError, match="start_base array but no start_relative"):
        ModelSet.load(d)


def test_unknown_and_newer_versions(tmp_path, v2_sets):
    d = tmp_path / "s"
    shutil.copytree(v2_sets / "lstm7", d)
    m = json.loads((d / "manifest.json").read_text())
    for version, msg in ((4, "upgrade hapticpose"), ("3", "version '3'"), (0, "version 0")):
        m["version"] = version
        reseal(d, m)
        with pytest.raises(ModelFileError, match=msg):
            ModelSet.load(d)


# --- save / load ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_save_load_round_trip(tmp_path, v2_sets, name):
    models = ModelSet.load(v2_sets / name)
    models.save(tmp_path / "again")
    loaded = ModelSet.load(tmp_path / "again")
    _assert_same(_predict(models), _predict(loaded), atol=0)
    assert loaded.calibration == models.calibration and loaded.envelope == models.envelope
    assert loaded.manifest["data"] == models.manifest["data"]
    prov = loaded.manifest["provenance"]
    assert prov["numpy_version"] == np.__version__ and prov["python_version"]
    assert prov["cpu"] is None or isinstance(prov["cpu"], str)


def test_save_replaces_a_whole_set_and_refuses_other_folders(tmp_path, v2_sets):
    target = tmp_path / "t"
    shutil.copytree(v2_sets / "lstm7", target)        # odometry prior: has motion/
    gamma = ModelSet.load(v2_sets / "mlp9")           # Γ-difference prior: no motion/
    gamma.save(target)
    assert not (target / "motion").exists()
    assert ModelSet.load(target).motion_prior.form == "gamma-difference"
    assert [p.name for p in tmp_path.iterdir()] == ["t"]      # no temporary left
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ModelFileError, match="not a model set; refusing"):
        gamma.save(other)
    assert (other / "keep.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(ModelFileError, match="not a folder"):
        gamma.save(tmp_path / "file")


def test_two_rename_fallback(tmp_path, v2_sets, monkeypatch):
    monkeypatch.setattr(setfiles, "_USE_EXCHANGE", [False])
    target = tmp_path / "t"
    shutil.copytree(v2_sets / "lstm7", target)
    ModelSet.load(v2_sets / "gp5").save(target)
    assert ModelSet.load(target).observation.backend == "gp"
    assert [p.name for p in tmp_path.iterdir()] == ["t"]


# --- refusals ---------------------------------------------------------------------------------

def _edit_weights(path: Path, key: str, fn) -> None:  # noqa: ANN001
    from safetensors.numpy import load, save

    arrays = dict(load(path.read_bytes()))
    arrays[key] = fn(arrays[key].copy())
    path.write_bytes(save(arrays))
    comp_path = path.parent / "component.json"
    comp = json.loads(comp_path.read_text())
    comp["weights"]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    comp_path.write_text(json.dumps(comp))


def _nan_first(a):  # noqa: ANN001, ANN202
    a.flat[0] = np.nan
    return a


@pytest.mark.parametrize("case, msg", [
    ("nan_weight", "non-finite"),
    ("zero_scale", "a scale must be > 0"),
    ("zero_err_scale", "a scale must be > 0"),
    ("wrong_columns", "selects columns"),
    ("deleted_config_key", "key 'start_relative': Field required"),
    ("wrong_type", "key 'members': Input should be a valid integer"),
    # torch's reason (on the line after its header) is kept: which array, which shapes
    ("hidden_width", r"do not fit the manifest \(Error\(s\) in loading state_dict for "
                     r"WindowEnsemble: size mismatch for head\.layers\.0\.weight"),
    ("window", "window 4, manifest says 5"),
])
def test_resealed_bad_values_are_refused(tmp_path, v2_sets, case, msg):
    """Past the hashes (a set re-sealed after the edit): the schema and value checks."""
    d = tmp_path / "s"
    shutil.copytree(v2_sets / "lstm7", d)
    obs = d / "observation"
    comp = json.loads((obs / "component.json").read_text())
    if case == "nan_weight":
        _edit_weights(obs / "weights.safetensors", "net.head.layers.0.weight", _nan_first)
    elif case == "zero_scale":
        _edit_weights(obs / "weights.safetensors", "net.input.scale", lambda a: a * 0)
    elif case == "zero_err_scale":
        _edit_weights(d / "critic" / "weights.safetensors", "err_scale", lambda a: a * 0)
    elif case == "wrong_columns":
        _edit_weights(obs / "weights.safetensors", "net.input.columns", lambda a: a[::-1])
    else:
        if case == "deleted_config_key":
            del comp["config"]["start_relative"]
        elif case == "wrong_type":
            comp["config"]["members"] = "2"
        elif case == "hidden_width":
            comp["config"]["net"]["hidden"] = [9]
        elif case == "window":
            comp["window"] = 4
        (obs / "component.json").write_text(json.dumps(comp))
    with pytest.raises(ModelFileError, match="changed since"):
        ModelSet.load(d)                               # the hashes see every edit first
    reseal(d)
    with pytest.raises(ModelFileError, match=msg) as info:
        ModelSet.load(d)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("case, msg", [
    ("extra_file", "does not list"),
    ("extra_in_component", "does not list"),
    ("changed_json", "calibration.json: changed since"),
    ("removed_json", "calibration.json: missing"),
    ("changed_manifest", "manifest.json: changed since"),
    ("symlink", "symbolic link"),
])
def test_files_added_removed_or_changed_are_refused(tmp_path, v2_sets, case, msg):
    d = tmp_path / "s"
    shutil.copytree(v2_sets / "gp5", d)
    ModelSet.load(d)
    if case == "extra_file":
        (d / "README.txt").write_text("hello")
    elif case == "extra_in_component":
        (d / "critic" / "weights.safetensors.bak").write_bytes(b"x")
    elif case == "changed_json":
        cal = json.loads((d / "calibration.json").read_text())
        cal["pf"]["likelihood_tail"] = 0.5
        (d / "calibration.json").write_text(json.dumps(cal))
    elif case == "removed_json":
        (d / "calibration.json").unlink()
    elif case == "changed_manifest":
        m = json.loads((d / "manifest.json").read_text())
        m["training"] = {"note": "edited"}
        (d / "manifest.json").write_text(json.dumps(m))
    elif case == "symlink":
        (d / "link").symlink_to("/etc/hostname")
    with pytest.raises(ModelFileError, match=msg):
        ModelSet.load(d)


@pytest.mark.parametrize("edit, msg", [
    (lambda e: e.pop("step"), "envelope.json: missing key 'step'"),
    (lambda e: e.update(low=e["high"]), "envelope.json: a range has low >= high"),
    (lambda e: e.update(pose_cov=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]),
     "envelope.json: pose_cov is not positive definite"),
])
def test_a_malformed_envelope_is_refused_at_load_naming_its_file(tmp_path, edit, msg):
    """Sealed but malformed: the load names envelope.json, instead of the first episode run
    through the gate failing with the envelope's message."""
    from hapticpose.estimation.envelope import fit_envelope

    models = ModelSet.load(FIXTURES / "lstm7")
    models.envelope = fit_envelope(synthetic_episodes(n=3, rows=40, seed=2))
    models.save(tmp_path / "s")
    ModelSet.load(tmp_path / "s")
    envelope = json.loads((tmp_path / "s" / "envelope.json").read_text())
    edit(envelope)
    (tmp_path / "s" / "envelope.json").write_text(json.dumps(envelope))
    reseal(tmp_path / "s")
    with pytest.raises(ModelFileError) as exc:
        ModelSet.load(tmp_path / "s")
    assert str(exc.value) == f"{tmp_path / 's' / 'envelope.json'}: {msg.split(': ', 1)[1]}"
    models.envelope = envelope
    with pytest.raises(ModelFileError, match="envelope.json: "):
        models.save(tmp_path / "t")
    assert not (tmp_path / "t").exists()


def test_calibration_must_be_finite(tmp_path, v2_sets):
    models = ModelSet.load(v2_sets / "gp5")
    models.calibration = {"pf": {"likelihood_tail": float("nan")}}
    with pytest.raises(ModelFileError, match="'pf.likelihood_tail' is not a finite number"):
        models.save(tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


# --- fuzz -------------------------------------------------------------------------------------

#: Parsed-JSON subtrees that hold free-form records (no effect on predictions).
FREE = ("training", "data", "info", "upgraded", "provenance")
REPLACEMENTS = [None, "x", True, -1, 0, 2.5, 1e308, float("nan"), [], {}, [1, 2, 3],
                {"a": 1}]


def _paths(obj, prefix=()):  # noqa: ANN001, ANN202
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _mutate(obj, path, op, value):  # noqa: ANN001, ANN202
    parent = obj
    for p in path[:-1]:
        parent = parent[p]
    key = path[-1]
    if op == "delete":
        del parent[key]
    else:
        parent[key] = value


@pytest.fixture(scope="module")
def fuzz_base(v2_sets):
    return {name: (_predict(ModelSet.load(v2_sets / name))) for name in ("lstm7", "mlp9")}


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(["lstm7", "mlp9"]),
       file=st.sampled_from(["manifest.json", "observation/component.json",
                             "critic/component.json", "transition/component.json"]),
       pick=st.integers(0, 10 ** 6), op=st.sampled_from(["delete", "replace"]),
       value=st.sampled_from(REPLACEMENTS), sealed=st.booleans())
def test_fuzz_manifest_and_component_json(tmp_path_factory, v2_sets, fuzz_base, name, file,
                                          pick, op, value, sealed):
    """Random deletions / type or value changes: ModelFileError, or a set that predicts the same
    (free-form records) or — when re-sealed with a valid new value — finite outputs."""
    d = tmp_path_factory.mktemp("fuzz") / name
    shutil.copytree(v2_sets / name, d)
    data = json.loads((d / file).read_text())
    paths = [p for p in _paths(data) if p]
    path = paths[pick % len(paths)]
    original = json.dumps(data, sort_keys=True)
    _mutate(data, path, op, value)
    changed = json.dumps(data, sort_keys=True) != original
    if file == "manifest.json" and sealed:
        reseal(d, data)
    else:
        (d / file).write_text(json.dumps(data))
        if sealed:
            reseal(d)
    try:
        models = ModelSet.load(d)
    except ModelFileError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    assert sealed or not changed, f"an unsealed edit of {file} at {path} was accepted"
    free = any(p in FREE for p in path if isinstance(p, str))
    assert free or not changed or op != "delete", f"deleting {path} of {file} was accepted"
    out = _predict(models)
    if free or not changed:
        _assert_same(fuzz_base[name], out, atol=0)    # never a silent shift
    else:
        # a re-sealed, schema-valid new value (a deliberate edit): finite, never NaN
        assert all(np.isfinite(v).all() for v in out.values()), (file, path, value)
        assert not (isinstance(value, float) and math.isnan(value)), (file, path)


# --- crash during save ------------------------------------------------------------------------

CHILD = r"""
import os, sys, time
from pathlib import Path
import torch
torch.set_num_threads(1)
from hapticpose.estimation.learned import setfiles
from hapticpose.estimation.models import ModelSet
target, mode, marker = sys.argv[1:4]
models = ModelSet.load(target)
models.observation.coder.xy_mean = models.observation.coder.xy_mean + 5.0
models.critic.calibration = models.critic.calibration * 2.0

def stall(*args, **kwargs):
    Path(marker).write_text("ready")
    time.sleep(600)

if mode == "swap":
    setfiles._swap_into_place = stall
else:
    n, count, real = int(mode), [0], os.fsync
    def fsync(fd):
        real(fd)
        count[0] += 1
        if count[0] == n:
            stall()
    os.fsync = fsync
models.save(target)
Path(marker).write_text("finished")
"""


def _kill_during_save(tmp_path: Path, target: Path, mode: str) -> None:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    marker = tmp_path / f"marker-{mode}"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    child = subprocess.Popen([sys.executable, str(script), str(target), mode, str(marker)],
                             env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 180
        while not marker.exists() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert marker.exists(), child.stderr.read().decode()[-2000:] if child.poll() else "slow"
        assert marker.read_text() == "ready"
        os.kill(child.pid, signal.SIGKILL)
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(timeout=30)
        child.stderr.close()


@pytest.mark.parametrize("mode", ["swap"])
def test_kill_during_save_keeps_the_old_set(tmp_path, v2_sets, mode):
    target = tmp_path / "sets" / "lstm7"
    target.parent.mkdir()
    shutil.copytree(v2_sets / "lstm7", target)
    old = _predict(ModelSet.load(target))
    before = _tree_hash(target)
    _kill_during_save(tmp_path, target, mode)
    assert _tree_hash(target) == before                  # not one file of the old set touched
    _assert_same(old, _predict(ModelSet.load(target)), atol=0)
    left = [p.name for p in target.parent.iterdir() if p.name != "lstm7"]
    assert left and all(n.startswith(".lstm7.tmp-") for n in left)
    # the same edit, saved without a crash, does change the predictions (the test can fail)
    models = ModelSet.load(target)
    models.observation.coder.xy_mean = models.observation.coder.xy_mean + 5.0
    models.save(target)
    assert not np.allclose(_predict(ModelSet.load(target))["z"], old["z"])
    assert [p.name for p in target.parent.iterdir()] == ["lstm7"]  # the killed save's temp gone


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["1", "3", "6", "12", "17"])
def test_kill_during_save_at_more_points(tmp_path, v2_sets, mode):
    target = tmp_path / "sets" / "mlp9"
    target.parent.mkdir()
    shutil.copytree(v2_sets / "mlp9", target)
    old = _predict(ModelSet.load(target))
    _kill_during_save(tmp_path, target, mode)
    _assert_same(old, _predict(ModelSet.load(target)), atol=0)


def test_train_refuses_a_bad_out_before_training(tmp_path, capsys):
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    start = time.perf_counter()
    assert main(["train", "--data", str(tmp_path), "--out", str(other)]) == 1
    assert "not a model set" in capsys.readouterr().err
    assert time.perf_counter() - start < 30 and (other / "keep.txt").read_text() == "mine"


def test_schema_errors_stay_on_one_line_whatever_the_key():
    from hapticpose.estimation.learned import schema

    with pytest.raises(ValueError) as info:
        schema.validate(schema.BaseSet, {"sha256": "0" * 64, "path": None, "a\nb": 1},
                        "manifest.json")
    assert "\n" not in str(info.value) and "a\\nb" in str(info.value)
