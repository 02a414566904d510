"""``hapticpose demo`` end to end on tiny settings (the full default is `bash scripts/demo`)."""

import json

import pytest

from hapticpose.cli import main


def _run(tmp_path, *extra):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--episodes", "8", "--epochs", "1", *extra])
    assert rc == 0
    report = json.loads((out / "demo.json").read_text())
    return out, report


def test_demo_collects_trains_and_evaluates_every_estimator(tmp_path):
    out, report = _run(tmp_path, "--goals", "0")
    assert report["data"]["episodes"] == 8
    results = report["estimation"]["results"]
    assert set(results) == {"observation", "ukf", "pf", "fixed-lag", "smoother"}
    for m in results.values():
        assert m["position_rmse_mm"] > 0 and 0 <= m["coverage95"] <= 1
    assert "reach" not in report
    assert list((out / "plots" / "estimation").rglob("*.png"))
    # A second run starts from fresh episodes, not the first run's store.
    _, again = _run(tmp_path, "--goals", "0")
    assert again["data"]["episodes"] == 8


@pytest.mark.slow
def test_demo_reaches_goals_with_each_controller(tmp_path):
    out, report = _run(tmp_path, "--goals", "1")
    assert set(report["reach"]) == {"hs", "mpc-cov"}
    for summary in report["reach"].values():
        assert summary["goals"] == 1 and 0 <= summary["success_rate"] <= 1
    assert list((out / "plots" / "reach").glob("*.png"))
