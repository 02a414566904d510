"""Tests of the MuJoCo hand: scenes, grasp/drop/overload, determinism, ranges, store and replay."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from hapticpose.data import EpisodeStore  # noqa: E402
from hapticpose.drivers import EpisodeEnded, ReplayHand  # noqa: E402
from hapticpose.drivers.sim import (  # noqa: E402
    OBJECTS,
    CollectConfig,
    UnknownObjectError,
    collect,
    iter_episodes,
)
from hapticpose.drivers.sim.collect import run_episode  # noqa: E402
from hapticpose.drivers.sim.objects import object_spec, scene_xml, set_object_mass  # noqa: E402
from hapticpose.drivers.sim.sim_hand import SimConfig, SimHand, SimulationError  # noqa: E402

#: Min / max of ``features`` in the published data, cyl30 alone and all five objects (measured
#: with `load_episodes`; `test_published_ranges_are_the_datasets` re-measures them).
PUBLISHED_CYL30_MIN = np.array([0.0022, 0.0042, -193.0, 0.0, -26.0, -144.0])
PUBLISHED_CYL30_MAX = np.array([0.5677, 0.518, 15.0, 195.0, 322.0, 383.0])
PUBLISHED_MIN = np.array([0.0022, 0.0042, -195.0, -2.0, -240.0, -364.0])
PUBLISHED_MAX = np.array([0.6881, 0.6667, 36.0, 198.0, 479.0, 577.0])


def _warnings(data) -> dict[str, int]:  # noqa: ANN001
    return {mujoco.mjtWarning(i).name: int(w.number)
            for i, w in enumerate(data.warning) if w.number}


@pytest.mark.parametrize("name", list(OBJECTS))
def test_every_scene_loads_and_steps_one_second_without_warnings(name: str) -> None:
    spec = object_spec(name)
    model = mujoco.MjModel.from_xml_string(scene_xml(spec))
    # The compiled mass is the table's (from a density; nothing is scaled after compiling).
    assert model.body("object").mass[0] == pytest.approx(spec.mass_kg, rel=1e-5)
    data = mujoco.MjData(model)
    data.qpos[model.joint("object_y").qposadr[0]] = spec.grasp_y_mm / 1000.0
    data.ctrl[:] = 0.004  # close the fingers while it falls: contacts happen
    mujoco.mj_step(model, data, nstep=int(round(1.0 / model.opt.timestep)))
    assert _warnings(data) == {}
    assert np.isfinite(data.qpos).all()


def test_hand_model_alone_loads() -> None:
    from hapticpose.drivers.sim.objects import HAND_XML

    model = mujoco.MjModel.from_xml_path(str(HAND_XML))
    assert model.nu == 2 and model.ntendon == 2


def test_checked_in_scene_file_is_the_generated_one_and_matches_the_simhand_model() -> None:
    """assets/scene.xml (cyl30) stands alone, is up to date, and is SimHand's model."""
    from hapticpose.drivers.sim.objects import ASSET_DIR, SCENE_FILE, scene_file_xml

    path = ASSET_DIR / SCENE_FILE
    assert path.read_text() == scene_file_xml(object_spec("cyl30")), \
        "assets/scene.xml is stale: rewrite it with scene_file_xml(object_spec('cyl30'))"
    spec = object_spec("cyl30")
    alone = mujoco.MjModel.from_xml_path(str(path))
    used = SimHand("cyl30", seed=0).model
    assert (alone.nq, alone.nv, alone.ngeom, alone.nu) == (used.nq, used.nv, used.ngeom, used.nu)
    assert alone.body("object").mass[0] == pytest.approx(spec.mass_kg, rel=1e-5)
    for key in ("body_mass", "body_inertia", "body_subtreemass", "dof_invweight0", "geom_size"):
        np.testing.assert_array_equal(getattr(alone, key), getattr(used, key), err_msg=key)
    # From the keyframe, closing the fingers for 1 s does the same in both models.
    runs = []
    for model in (alone, used):
        data = mujoco.MjData(model)
        data.qpos[:] = alone.key_qpos[0]
        data.ctrl[:] = 0.004
        mujoco.mj_step(model, data, nstep=int(round(1.0 / model.opt.timestep)))
        assert _warnings(data) == {}
        runs.append(data.qpos.copy())
    np.testing.assert_array_equal(runs[0], runs[1])


def test_set_object_mass_recomputes_the_derived_constants() -> None:
    """Scaling the mass after compiling gives the model a compiled heavier object would have."""
    import dataclasses

    spec = object_spec("sqr")
    heavy = dataclasses.replace(spec, mass_kg=2.5 * spec.mass_kg)
    scaled = mujoco.MjModel.from_xml_string(scene_xml(spec))
    set_object_mass(scaled, heavy)
    compiled = mujoco.MjModel.from_xml_string(scene_xml(heavy))
    for key in ("body_mass", "body_inertia", "body_subtreemass", "dof_invweight0"):
        np.testing.assert_allclose(getattr(scaled, key), getattr(compiled, key), rtol=1e-6,
                                   err_msg=key)


@pytest.mark.parametrize("name", list(OBJECTS))
def test_every_object_has_a_stand_alone_scene(name: str, tmp_path) -> None:  # noqa: ANN001
    from hapticpose.drivers.sim.objects import HAND_XML, scene_file_xml

    spec = object_spec(name)
    path = tmp_path / f"scene_{name}.xml"
    path.write_text(scene_file_xml(spec, str(HAND_XML)))
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.body("object").mass[0] == pytest.approx(spec.mass_kg, rel=1e-5)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    assert data.qpos[model.joint("object_y").qposadr[0]] == pytest.approx(spec.grasp_y_mm / 1e3)


@pytest.mark.parametrize("name", list(OBJECTS))
def test_every_object_grasps_and_holds(name: str) -> None:
    with SimHand(name, seed=3) as hand:
        s0 = hand.grasp()
        assert abs(s0.load[0]) >= 60 and abs(s0.load[1]) >= 60  # the soft one relaxes
        for _ in range(20):
            hand.apply(np.zeros(2))
        assert hand.finger_contacts().all()
        assert all(v == 0 for v in hand.warning_counts().values())


def test_closing_grasps_and_holds_the_cylinder() -> None:
    with SimHand("cyl30", seed=0) as hand:
        s0 = hand.grasp()
        p0 = hand.true_pose()
        assert np.sign(s0.load).tolist() == [-1.0, 1.0]  # opposite conventions, like the rig
        assert 70 <= abs(s0.load[0]) <= 110 and 70 <= abs(s0.load[1]) <= 110
        for _ in range(50):  # 5 s of holding still
            s = hand.apply(np.zeros(2))
        p = hand.true_pose()
        assert hand.end_reason is None
        assert np.linalg.norm(p[:2] - p0[:2]) < 3.0  # mm: held, not sliding out
        assert hand.finger_contacts().all()
        assert s.time == pytest.approx(5.0)


def test_opening_drops_the_object() -> None:
    with SimHand("cyl30", seed=1) as hand:
        hand.grasp()
        before = hand.true_pose()
        with pytest.raises(EpisodeEnded) as end:
            for _ in range(300):
                before = hand.true_pose()
                hand.apply(np.array([-0.015, -0.015]))
        assert end.value.reason == "drop"
        assert hand.end_reason == "drop"
        # The final row is taken as the object starts to fall (the published last-step jump of
        # a drop has a median of 7 mm), not after it has fallen out of the hand.
        jump = np.linalg.norm(hand.true_pose()[:2] - before[:2])
        assert jump < 25.0
        assert hand.read().time <= hand.step_index * 0.1 + 1e-9
        with pytest.raises(EpisodeEnded):
            hand.apply(np.zeros(2))  # over is over


def test_squeezing_past_the_threshold_ends_with_load() -> None:
    with SimHand("cyl30", seed=2) as hand:
        hand.grasp()
        with pytest.raises(EpisodeEnded) as end:
            for _ in range(300):
                hand.apply(np.array([0.02, 0.02]))
        assert end.value.reason == "load"
        assert np.abs(hand.read().load).max() >= hand.config.overload_units


def test_rolling_moves_the_object_sideways_and_turns_it() -> None:
    """Differential actuation rolls the object on the pads (x and θ change, both ways).

    θ follows the published convention: rolling toward +x turns it negative.
    """
    with SimHand("cyl30", seed=4) as hand:
        hand.grasp()
        x0 = hand.true_pose()
        for _ in range(60):
            hand.apply(np.array([0.01, -0.01]))
        x1 = hand.true_pose()
        for _ in range(120):
            hand.apply(np.array([-0.01, 0.01]))
        x2 = hand.true_pose()
    assert x1[0] - x0[0] > 10.0 and x2[0] - x1[0] < -20.0  # mm, toward +x then -x
    assert x1[2] - x0[2] < -0.1 and x2[2] - x1[2] > 0.2  # rad, it rolls


def test_same_seed_same_episode_and_different_seed_differs() -> None:
    cfg = CollectConfig(object_name="cyl30", episodes=2, seed=7, max_steps=120, progress=False)
    a = list(iter_episodes(cfg))
    b = list(iter_episodes(cfg))
    c = list(iter_episodes(CollectConfig(object_name="cyl30", episodes=2, seed=8, max_steps=120,
                                         progress=False)))
    for ea, eb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ea.features, eb.features)
        np.testing.assert_array_equal(ea.pose, eb.pose)
        np.testing.assert_array_equal(ea.action, eb.action)
        assert ea.content_hash == eb.content_hash
    assert a[0].content_hash != c[0].content_hash


def test_features_stay_within_the_published_ranges_and_units() -> None:
    eps = list(iter_episodes(CollectConfig(object_name="cyl30", episodes=4, seed=5, max_steps=400,
                                           progress=False)))
    feats = np.concatenate([e.features for e in eps])
    assert (feats >= PUBLISHED_CYL30_MIN).all() and (feats <= PUBLISHED_CYL30_MAX).all()
    # Loads and FlX counts are integers; positions are on the servo's quantisation grid.
    np.testing.assert_array_equal(feats[:, 2:], np.round(feats[:, 2:]))
    grid = feats[:, :2] / 3.256e-4
    np.testing.assert_allclose(grid, np.round(grid), atol=1e-6)
    acts = np.concatenate([e.action for e in eps])
    assert acts.min() >= -0.015 and acts.max() <= 0.02
    assert np.median(np.diff(eps[0].time)) == pytest.approx(0.1)
    # Not a fixed function of the angles: stale readings repeat, the FlX signal moves.
    steps = np.concatenate([np.all(np.diff(e.features[:, :2], axis=0) == 0, axis=1) for e in eps])
    assert 0.03 < steps.mean() < 0.3
    assert feats[:, 4:].std(axis=0).min() > 2.0


@pytest.mark.parametrize("name", [n for n in OBJECTS if n != "cyl30"])
def test_every_objects_features_stay_within_the_published_ranges(name: str) -> None:
    eps = list(iter_episodes(CollectConfig(object_name=name, episodes=2, seed=5, max_steps=200,
                                           progress=False)))
    feats = np.concatenate([e.features for e in eps])
    assert (feats >= PUBLISHED_MIN).all() and (feats <= PUBLISHED_MAX).all()


@pytest.mark.realdata
@pytest.mark.slow
def test_published_ranges_are_the_datasets(real_data_dir) -> None:  # noqa: ANN001
    from hapticpose.data import load_episodes

    lo, hi = [], []
    for obj in ("cyl30", "cyl20", "sqr", "ellipse", "crescent"):
        f = np.concatenate([e.features for e in
                            load_episodes([real_data_dir / "rollout_plans" / obj]).episodes])
        lo.append(f.min(axis=0))
        hi.append(f.max(axis=0))
        if obj == "cyl30":
            np.testing.assert_allclose(lo[0], PUBLISHED_CYL30_MIN, atol=1e-4)
            np.testing.assert_allclose(hi[0], PUBLISHED_CYL30_MAX, atol=1e-4)
    np.testing.assert_allclose(np.min(lo, axis=0), PUBLISHED_MIN, atol=1e-4)
    np.testing.assert_allclose(np.max(hi, axis=0), PUBLISHED_MAX, atol=1e-4)


def test_store_round_trip_and_replay_reproduces_the_logged_episode(tmp_path) -> None:  # noqa: ANN001
    cfg = CollectConfig(object_name="cyl30", episodes=2, out=str(tmp_path / "store"), seed=9,
                        max_steps=150, progress=False)
    originals = list(iter_episodes(cfg))
    collect(cfg)
    loaded = EpisodeStore(tmp_path / "store").load()
    assert [e.name for e in loaded] == [e.name for e in originals]
    for orig, back in zip(originals, loaded, strict=True):
        for key in ("time", "features", "action", "pose", "setpoint"):
            np.testing.assert_array_equal(getattr(orig, key), getattr(back, key))
        assert back.end_reason == orig.end_reason and back.object == "cyl30"
        # Replay through the Hand interface gives the log back, row by row.
        hand = ReplayHand(back)
        rows, poses = [hand.grasp().features], [hand.true_pose()]
        while True:
            try:
                rows.append(hand.apply(hand.logged_action()).features)
                poses.append(hand.true_pose())
            except EpisodeEnded:
                break
        np.testing.assert_array_equal(np.array(rows), orig.features)
        np.testing.assert_array_equal(np.array(poses), orig.pose)


def test_simulated_episode_replays_to_the_same_features_when_rerun() -> None:
    """Feeding a logged episode's actions to a fresh SimHand of the same seed reproduces it."""
    cfg = CollectConfig(object_name="cyl30", episodes=1, seed=12, max_steps=100, progress=False)
    ep = next(iter_episodes(cfg))
    hand_seed = int(np.random.SeedSequence(12).spawn(2)[0].generate_state(1)[0])
    with SimHand("cyl30", hand_seed) as hand:
        rows = [hand.grasp().features]
        for a in ep.action[:-1]:
            try:
                rows.append(hand.apply(a).features)
            except EpisodeEnded:
                rows.append(hand.read().features)
                break
    np.testing.assert_array_equal(np.array(rows), ep.features)


def test_episode_rows_are_consistent() -> None:
    with SimHand("cyl20", seed=6) as hand:
        rng = np.random.default_rng(0)
        ep = run_episode(hand, rng, CollectConfig(max_steps=60), "t")
    assert len(ep) == len(ep.pose) and ep.pose[0, 2] == 0.0  # cylinders: θ relative to row 0
    np.testing.assert_array_equal(ep.action[-1], np.zeros(2))
    assert ep.end_reason in ("drop", "load", "ok")


def test_unknown_object_and_bad_config_fail_clearly() -> None:
    with pytest.raises(UnknownObjectError, match="known: cyl30"):
        SimHand("teapot", seed=0)
    with pytest.raises(SimulationError, match="timestep"):
        SimHand("cyl30", seed=0, config=SimConfig(control_period_s=1e-4))
    with SimHand("cyl30", seed=0) as hand, pytest.raises(SimulationError, match="before grasp"):
        hand.read()


def test_action_is_clipped_and_checked() -> None:
    with SimHand("cyl30", seed=0) as hand:
        hand.grasp()
        sp0 = hand.setpoint
        hand.apply(np.array([1.0, -1.0]))
        np.testing.assert_allclose(hand.setpoint - sp0, 0.08 * np.array([0.02, -0.015]), atol=1e-12)
        with pytest.raises(ValueError, match="shape"):
            hand.apply(np.zeros(3))


def _pose_fit_error_mm(train, test, columns) -> float:  # noqa: ANN001
    from sklearn.neighbors import KNeighborsRegressor
    from sklearn.preprocessing import StandardScaler

    xtr = np.concatenate([e.features[:, columns] for e in train])
    xte = np.concatenate([e.features[:, columns] for e in test])
    ytr = np.concatenate([e.pose[:, :2] for e in train])
    yte = np.concatenate([e.pose[:, :2] for e in test])
    sc = StandardScaler().fit(xtr)
    knn = KNeighborsRegressor(n_neighbors=10).fit(sc.transform(xtr), ytr)
    err = np.linalg.norm(knn.predict(sc.transform(xte)) - yte, axis=1)
    return float(np.sqrt(np.mean(err**2)))


def test_pose_is_not_a_fixed_function_of_the_actuator_angles() -> None:
    """Sliding, rolling, tendon slack and noise: angles alone leave millimetres of error."""
    cfg = CollectConfig(object_name="cyl30", episodes=14, seed=21, max_steps=200, progress=False)
    eps = list(iter_episodes(cfg))
    rmse = _pose_fit_error_mm(eps[:10], eps[10:], [0, 1])
    assert 1.5 < rmse < 40.0  # mm; the upper bound only catches a broken fit
    # Loads and FlX counts carry pose information on their own (published cyl30, 10 training
    # episodes, the same kNN: 19.3 mm vs 31.9 mm for predicting the mean). All six together need
    # not beat the angles with so few episodes: on the published data they do not either
    # (12.2 vs 10.3 mm), since per-episode load and FlX offsets mislead a nearest-neighbour fit.
    ytr = np.concatenate([e.pose[:, :2] for e in eps[:10]])
    yte = np.concatenate([e.pose[:, :2] for e in eps[10:]])
    mean_rmse = float(np.sqrt(np.mean(np.sum((yte - ytr.mean(axis=0)) ** 2, axis=1))))
    assert _pose_fit_error_mm(eps[:10], eps[10:], [2, 3, 4, 5]) < 0.8 * mean_rmse


@pytest.mark.slow
def test_per_step_observation_model_lands_in_the_real_data_regime() -> None:
    """A per-step MLP on set 7: a few mm (the published cyl30 gives about 6 mm), not near zero."""
    import importlib.util
    import pathlib

    spec = importlib.util.spec_from_file_location(
        "bench_sim", pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "sim.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    train = list(iter_episodes(CollectConfig(object_name="cyl30", episodes=80, seed=31,
                                             progress=False)))
    test = list(iter_episodes(CollectConfig(object_name="cyl30", episodes=20, seed=32,
                                            progress=False)))
    r = bench.observation_rmse(train, test)
    assert 2.5 < r["position_rmse_mm"] < 15.0
    assert r["position_rmse_mm"] < 0.5 * r["constant_baseline_rmse_mm"]
