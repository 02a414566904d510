"""The own episode store, feature sets, splits and the Episode's validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hapticpose.data import (
    FEATURE_SETS,
    DatasetError,
    Episode,
    EpisodeStore,
    SplitConfig,
    feature_set,
    load_episodes,
    read_episode_file,
    read_published_file,
    split_episodes,
    write_episode_file,
)
from tests.data.fakes import published_payload, write_published


def _episode(seed: int = 0, rows: int = 15, obj: str = "cyl30", plan: str = "plan1",
             pose: bool = True) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        name=f"{obj}/{plan}/ep{seed}", object=obj, time=np.cumsum(rng.uniform(0.05, 0.2, rows)),
        features=rng.standard_normal((rows, 6)), action=rng.uniform(-0.015, 0.02, (rows, 2)),
        pose=rng.standard_normal((rows, 3)) if pose else None, end_reason="load",
        settings={"closing_load": 80.0}, plan=plan,
    )


def _same(a: Episode, b: Episode) -> None:
    for key in ("time", "features", "action", "pose", "setpoint"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None)
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y)
    assert (a.name, a.object, a.end_reason, a.settings, a.plan, a.content_hash) == \
        (b.name, b.object, b.end_reason, b.settings, b.plan, b.content_hash)


def test_store_round_trip_is_exact(tmp_path):
    eps = [_episode(i) for i in range(4)] + [_episode(9, pose=False)]
    store = EpisodeStore(tmp_path / "store")
    store.write(eps)
    back = store.load()
    assert len(back) == 5
    for a, b in zip(eps, back, strict=True):
        _same(a, b)
    # No temporary files are left behind by the atomic writes.
    assert not [p for p in (tmp_path / "store").rglob("*") if p.name.startswith(".")]
    manifest = json.loads((tmp_path / "store" / "manifest.json").read_text())
    assert manifest["format"] == "hapticpose-episode-store" and len(manifest["episodes"]) == 5
    # load_episodes finds the store by its manifest and gives the same episodes.
    for a, b in zip(eps, load_episodes(tmp_path / "store").episodes, strict=True):
        _same(a, b)


def test_published_to_store_round_trip(tmp_path):
    path = write_published(tmp_path, "cyl30", 1, "s", published_payload(rows=25, seed=4))
    ep = read_published_file(path)
    back = read_episode_file(write_episode_file(tmp_path / "e.npz", ep))
    _same(ep, back)
    # The file is an ordinary npz that numpy reads without pickle.
    with np.load(tmp_path / "e.npz", allow_pickle=False) as z:
        assert set(z.files) == {"table", "metadata_json"}


@pytest.mark.parametrize("damage", ["truncate", "garbage", "flip_header"])
def test_corrupt_store_file_is_a_clear_error(tmp_path, damage):
    p = write_episode_file(tmp_path / "e.npz", _episode())
    data = p.read_bytes()
    if damage == "truncate":
        p.write_bytes(data[: len(data) // 3])
    elif damage == "garbage":
        p.write_bytes(b"\x00" * 100)
    else:
        p.write_bytes(data[:60] + b"X" * 20 + data[80:])
    with pytest.raises(DatasetError) as info:
        read_episode_file(p)
    assert str(p) in str(info.value)


def test_store_rejects_newer_version(tmp_path):
    store = EpisodeStore(tmp_path)
    store.write([_episode()])
    manifest = json.loads(store.manifest_path.read_text())
    manifest["version"] = 99
    store.manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="newer"):
        store.load()


def test_episode_validation():
    good = _episode()
    with pytest.raises(DatasetError, match=r"shape \(15, 6\)"):
        Episode(name="x", object="o", time=good.time, features=good.features[:, :5],
                action=good.action)
    with pytest.raises(DatasetError, match="row 3"):
        t = good.time.copy()
        t[3] = t[2]
        Episode(name="x", object="o", time=t, features=good.features, action=good.action)
    f = good.features.copy()
    f[7, 1] = np.nan  # a bad sensor read is a row problem: the episode loads, estimators gate it
    assert np.isnan(Episode(name="x", object="o", time=good.time, features=f,
                            action=good.action).features[7, 1])
    p = np.zeros((len(good), 3))
    p[7, 1] = np.nan
    with pytest.raises(DatasetError, match="row 7"):
        Episode(name="x", object="o", time=good.time, features=good.features,
                action=good.action, pose=p)
    with pytest.raises(DatasetError, match="end reason"):
        Episode(name="x", object="o", time=good.time, features=good.features,
                action=good.action, end_reason="exploded")
    assert not good.features.flags.writeable


def test_feature_sets_by_number_and_name():
    assert feature_set(7).column_names == ("q1", "q2", "L1", "L2", "F1", "F2")
    assert feature_set("7") is feature_set("angles+loads+forces")
    assert feature_set(9).glance and not feature_set(7).glance
    assert feature_set(8).columns == feature_set(5).columns
    assert feature_set(1).column_names == ("L1", "L2")
    assert feature_set(2).column_names == ("F1", "F2")
    assert len(FEATURE_SETS) == 9
    with pytest.raises(KeyError, match="valid"):
        feature_set(10)
    with pytest.raises(ValueError):
        feature_set(7).select(np.zeros((4, 5)))


def test_splits_are_deterministic_and_disjoint():
    eps = [_episode(i, plan=f"plan{i % 5}") for i in range(40)]
    a = split_episodes(eps, SplitConfig(seed=1))
    b = split_episodes(list(reversed(eps)), SplitConfig(seed=1))
    for role in a:
        assert {e.content_hash for e in a[role]} == {e.content_hash for e in b[role]}
        assert a[role], role
    hashes = [e.content_hash for role in a for e in a[role]]
    assert len(hashes) == len(set(hashes)) == 40
    c = split_episodes(eps, SplitConfig(seed=2))
    assert {e.content_hash for e in c["test"]} != {e.content_hash for e in a["test"]}
    plan = split_episodes(eps, SplitConfig(by="plan", seed=1, fractions={
        "train": 0.4, "critic": 0.2, "validation": 0.2, "test": 0.2}))
    plans = {role: {e.plan for e in plan[role]} for role in plan}
    roles = list(plans)
    for i, r in enumerate(roles):
        for s in roles[i + 1:]:
            assert not plans[r] & plans[s]
    with pytest.raises(ValueError):
        SplitConfig(fractions={"train": 0.5, "test": 0.2})
    with pytest.raises(ValueError, match="finite numbers"):
        SplitConfig(fractions={"train": float("nan"), "test": 1.0})


@pytest.mark.realdata
def test_real_splits_no_content_overlap(real_data_dir):
    eps = load_episodes(real_data_dir / "rollout_plans" / "cyl30").episodes
    parts = split_episodes(eps, SplitConfig(seed=0))
    sizes = {r: len(v) for r, v in parts.items()}
    assert sum(sizes.values()) == 170 and min(sizes.values()) >= 15
    hashes = [e.content_hash for v in parts.values() for e in v]
    assert len(set(hashes)) == len(hashes)


def test_merging_loads_keeps_one_copy_of_each_episode_and_counts_the_rest():
    from hapticpose.data.loader import LoadResult
    from tests.models.synth import synthetic_episodes

    a_eps, b_eps = (synthetic_episodes(n=3, rows=12, seed=1),
                    synthetic_episodes(n=2, rows=12, seed=2))
    first, second = LoadResult(files=3), LoadResult(files=3)
    for ep in a_eps:
        first.add(ep)
    for ep in [a_eps[0], *b_eps]:  # one episode both loads read
        second.add(ep)
    first.merge(second)
    assert [ep.content_hash for ep in first.episodes] == \
        [ep.content_hash for ep in [*a_eps, *b_eps]]
    assert first.files == 6 and first.duplicates_skipped == 1
    assert sum(first.files_per_object.values()) == 6
    assert sum(first.duplicates_per_object.values()) == 1


def test_the_default_shares_keep_the_test_role_of_the_earlier_split():
    """The test role is the last share of the seeded order: moving 5 % from the critic role to
    the validation role (the default since 2026-12-18) leaves the train and test roles as
    they were, so sets of either split are scored on the same episodes."""
    from hapticpose.data.splits import DEFAULT_FRACTIONS

    eps = [_episode(i) for i in range(60)]
    now = split_episodes(eps, SplitConfig(seed=3))
    before = split_episodes(eps, SplitConfig(seed=3, fractions={
        "train": 0.55, "critic": 0.15, "validation": 0.10, "test": 0.20}))
    assert DEFAULT_FRACTIONS == {"train": 0.55, "critic": 0.10, "validation": 0.15, "test": 0.20}
    for role in ("train", "test"):
        assert [e.content_hash for e in now[role]] == [e.content_hash for e in before[role]]
    assert (len(now["critic"]), len(now["validation"])) == (6, 9)


def test_train_split_fractions_are_checked_in_one_line():
    from hapticpose.estimation.training import TrainConfig, TrainingError, split_config

    cfg = split_config(TrainConfig(split_fractions=(0.4, 0.2, 0.2, 0.2)))
    assert cfg.fractions == {"train": 0.4, "critic": 0.2, "validation": 0.2, "test": 0.2}
    for bad in ((0.5, 0.5), (0.5, 0.5, 0.5, -0.5), (0.5, 0.2, 0.2, 0.2), (0.4, "x", 0.4, 0.2)):
        with pytest.raises(TrainingError, match="split_fractions"):
            split_config(TrainConfig(split_fractions=bad))
