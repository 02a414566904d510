"""The Rerun view: ``--rerun-save`` writes an .rrd that rerun's own reader loads, with the paths,
ellipses, particles and features; without rerun-sdk a one-line error says how to install it."""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import pytest

from hapticpose.cli import main

pytest.importorskip("rerun", reason="the optional 'viz' extra is not installed")


def rrd_rows(path) -> Counter:  # noqa: ANN001
    """Rows per entity path, read back with rerun's own RRD reader."""
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] += chunk.num_rows
    return rows


def rrd_values(path, entity: str, column: str) -> list:  # noqa: ANN001
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity:
            out += chunk.to_record_batch().column(column).to_pylist()
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from tests.models.synth import synthetic_episodes, train_synthetic_set

    eps = synthetic_episodes(n=10, rows=30, seed=5)
    store, models = train_synthetic_set(tmp_path_factory.mktemp("rerun"), eps, seed=2)
    return store, models, eps


def test_estimate_rerun_save_has_paths_ellipses_particles_features(trained, tmp_path):
    store, models, eps = trained
    rrd = tmp_path / "est.rrd"
    assert main(["estimate", "--models", str(models), "--data", str(store), "--estimator", "pf",
                 "--out", str(tmp_path / "e.npz"), "--rerun-save", str(rrd)]) == 0
    rows = rrd_rows(rrd)
    n = sum(len(e) for e in eps)
    for entity in ("/hand/estimate/position", "/hand/estimate/ellipse95", "/hand/particles",
                   "/hand/truth/position", "/features/q1", "/features/F2",
                   "/error/position_mm"):
        assert rows[entity] == n, (entity, rows)
    assert rows["/hand/estimate/path"] == len(eps) and rows["/hand/truth/path"] == len(eps)
    with np.load(tmp_path / "e.npz") as z:
        got = np.array(rrd_values(rrd, "/hand/estimate/position", "Points2D:positions"))
        np.testing.assert_allclose(got.reshape(-1, 2), z["mean"][:, :2], rtol=1e-6)
    particles = rrd_values(rrd, "/hand/particles", "Points2D:positions")
    assert len(particles) == n and all(len(p) == 64 for p in particles)


def test_evaluate_rerun_save(trained, tmp_path):
    store, models, eps = trained
    rrd = tmp_path / "ev.rrd"
    assert main(["evaluate", "--models", str(models), "--data", str(store), "--estimators",
                 "observation,pf", "--rerun-save", str(rrd)]) == 0
    rows = rrd_rows(rrd)
    # Both estimators log every held-out row; only the particle filter has particles.
    assert rows["/episodes"] >= 2 and rows["/hand/particles"] > 0
    assert rows["/hand/estimate/ellipse95"] == rows["/features/q1"] == 2 * rows["/hand/particles"]


def test_reach_and_record_logging(tmp_path):
    from hapticpose._cli.live import SampleLogger, log_reaches
    from hapticpose.control.runner import ReachOutcome
    from hapticpose.drivers.recorder import RecordConfig, record_episodes
    from hapticpose.drivers.replay import ReplayHand
    from hapticpose.viz.rerun_view import RerunView
    from tests.interop.conftest import synthetic_episode

    rng = np.random.default_rng(0)
    true = np.column_stack([np.linspace(0, 5, 12), np.full(12, 140.0), np.zeros(12)])
    o = ReachOutcome(goal_mm=np.array([5.0, 140.0]), true_pose=true, mean=true + 0.5,
                     cov=np.repeat(np.eye(3)[None], 12, 0), actions=rng.normal(size=(11, 2)),
                     end="done", ms_per_step=1.0)
    rrd = tmp_path / "r.rrd"
    with RerunView("hapticpose reach", save=rrd) as view:
        log_reaches(view, "hs", [o, o])
    rows = rrd_rows(rrd)
    assert rows["/hand/goal"] == 2 and rows["/hand/estimate/ellipse95"] == 24
    assert rows["/error/goal_distance_mm"] == 24
    src = synthetic_episode(20, seed=3)
    hand = ReplayHand(src)
    rrd = tmp_path / "rec.rrd"
    with RerunView("hapticpose record", save=rrd) as view:
        record_episodes(hand, RecordConfig(out=str(tmp_path / "st"), episodes=2, steps=7,
                                           fsync=False), "cyl30",
                        on_sample=SampleLogger(view, hand))
    rows = rrd_rows(rrd)
    assert rows["/features/q1"] == 14 and rows["/hand/truth/position"] == 14


def test_ellipse_polygon_is_the_95_percent_contour():
    from hapticpose.viz.rerun_view import CHI2_2DOF_95, ellipse_polygons

    rng = np.random.default_rng(2)
    a = rng.normal(size=(5, 2, 2))
    cov = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(2)
    mean = rng.normal(size=(5, 2))
    polys = ellipse_polygons(mean, cov)
    d = polys - mean[:, None]
    m2 = np.einsum("tpi,tij,tpj->tp", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(m2, CHI2_2DOF_95, rtol=1e-9)


def test_without_rerun_a_one_line_install_hint(trained, tmp_path, monkeypatch, capsys):
    store, models, _ = trained
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun → ImportError
    out = tmp_path / "e.npz"
    assert main(["estimate", "--models", str(models), "--data", str(store), "--out", str(out),
                 "--rerun"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "pip install -e '.[viz]'" in err
    assert not out.exists()  # checked before any work


def test_rerun_save_into_a_folder_is_refused(trained, tmp_path, capsys):
    store, models, _ = trained
    assert main(["estimate", "--models", str(models), "--data", str(store), "--out",
                 str(tmp_path / "e.npz"), "--rerun-save", str(tmp_path)]) == 1
    assert "FILE.rrd" in capsys.readouterr().err
