"""`evaluate`'s per-episode figures: where a pooled error comes from."""

import numpy as np


def test_episode_scores_say_which_episode_carries_the_error():
    """One confidently wrong episode among good ones carries nearly all the pooled NEES; the
    per-episode figures pool back to the pooled ones."""
    from hapticpose.data.episode import Episode
    from hapticpose.estimation.evaluation import episode_scores, score
    from hapticpose.estimation.trajectory import Trajectory

    rng = np.random.default_rng(3)
    episodes, trajs = [], []
    for i, (T, offset_mm) in enumerate(((50, 0.0), (80, 0.0), (30, 20.0))):
        pose = np.zeros((T, 3))
        cov = np.tile(np.diag([1.0, 1.0, 0.01]), (T, 1, 1))
        mean = pose + rng.normal(0.0, [1.0, 1.0, 0.1], (T, 3)) + [offset_mm, 0.0, 0.0]
        episodes.append(Episode(name=f"ep{i}", object="o", time=np.arange(T) * 0.1,
                                features=np.zeros((T, 6)), action=np.zeros((T, 2)), pose=pose))
        trajs.append(Trajectory(mean=mean, cov=cov))
    per = episode_scores(trajs, episodes)
    assert [e["episode"] for e in per] == ["ep0", "ep1", "ep2"]
    assert [e["rows"] for e in per] == [50, 80, 30]
    assert max(per, key=lambda e: e["nees_share"])["episode"] == "ep2"
    assert per[2]["nees_share"] > 0.9 and per[2]["position_share"] > 0.9
    assert np.isclose(per[2]["rows_share"], 30 / 160)
    pooled = score(trajs, episodes)
    assert np.isclose(sum(e["nees"] * e["rows"] for e in per) / 160, pooled["nees"])
    assert np.isclose(np.sqrt(sum(e["position_rmse_mm"] ** 2 * e["rows"] for e in per) / 160),
                      pooled["position_rmse_mm"])


def _records(rmse_mm, rows):
    return [{"episode": f"ep{i}", "rows": int(n), "position_rmse_mm": float(r)}
            for i, (r, n) in enumerate(zip(rmse_mm, rows, strict=True))]


def test_paired_differences_against_the_most_accurate():
    """The reference is the lowest pooled RMSE; the difference is the pooled one; an estimator
    better on every episode has an interval that excludes 0; an estimator that differs from the
    reference only on one episode of many has a spread as large as its difference."""
    from hapticpose.estimation.evaluation import paired_differences

    rng = np.random.default_rng(1)
    rows = rng.integers(100, 500, 30)
    base = rng.uniform(1.0, 6.0, 30)
    worse_everywhere = base * 1.1
    worse_once = base.copy()
    worse_once[4] = 4.0 * base[4]
    res = paired_differences({"a": _records(worse_everywhere, rows), "b": _records(base, rows),
                              "c": _records(worse_once, rows)}, seed=0)
    assert res["reference"] == "b" and set(res["estimators"]) == {"a", "c"}
    pooled = {k: np.sqrt(np.sum(v ** 2 * rows) / rows.sum())
              for k, v in (("a", worse_everywhere), ("b", base), ("c", worse_once))}
    a, c = res["estimators"]["a"], res["estimators"]["c"]
    assert np.isclose(a["position_rmse_difference_mm"], pooled["a"] - pooled["b"])
    assert a["interval90_mm"][0] > 0.0 and a["episodes_better"] == 0
    assert c["position_rmse_difference_mm"] > 0.0
    assert c["interval90_mm"][0] <= 1e-12 < c["interval90_mm"][1]
    assert c["bootstrap_sd_mm"] > 0.5 * c["position_rmse_difference_mm"]
    again = paired_differences({"a": _records(worse_everywhere, rows), "b": _records(base, rows),
                                "c": _records(worse_once, rows)}, seed=0)
    assert again == res


def test_paired_differences_needs_two_estimators_and_episodes_on_the_same_episodes():
    import pytest

    from hapticpose.estimation.evaluation import paired_differences

    assert paired_differences({"a": _records([1.0, 2.0], [10, 10])}, seed=0) is None
    assert paired_differences({"a": _records([1.0], [10]), "b": _records([2.0], [10])},
                              seed=0) is None
    other = _records([1.0, 2.0], [10, 10])
    other[1]["episode"] = "elsewhere"
    with pytest.raises(ValueError, match="other episodes"):
        paired_differences({"a": _records([1.0, 2.0], [10, 10]), "b": other}, seed=0)
