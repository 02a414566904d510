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
