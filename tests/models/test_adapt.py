"""`adapt`: fine-tuning a model set on a few labelled episodes of a new session."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest

from hapticpose.data import EpisodeStore
from hapticpose.estimation.adapt import (
    AdaptCommandConfig,
    AdaptConfig,
    AdaptError,
    adapt,
    adapt_set,
    base_calibration_episodes,
    selection_folds,
    split_adaptation,
)
from hapticpose.estimation.learned.fitting import FitConfig
from hapticpose.estimation.metrics import position_rmse_mm
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.training import TrainConfig, train
from tests.models.synth import synthetic_episodes

#: A tiny set on disk (feature set 7, LSTM Γ), read-only: the fast tests adapt it.
TINY = Path(__file__).resolve().parent / "fixtures" / "v1" / "lstm7"

#: Quick fine-tuning for the synthetic tests.
FAST = AdaptConfig(strengths=(1.0, 0.01), calibrate=False)
#: The quickest, for the tests of the command's plumbing.
QUICKEST = AdaptConfig(strengths=(0.1,), fit=FitConfig(epochs=3, batch_size=128, lr=1e-3,
                                                      weight_decay=0.0, patience=2),
                       calibrate=False)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt")
    eps = synthetic_episodes(n=30, rows=70, seed=2)
    models, _ = train(TrainConfig(out=str(root / "base"), features=7, observation="mlp",
                                  seed=0, epochs=30, members=1, calibrate=False,
                                  relative_angles=False, progress=False), episodes=eps)
    return root, ModelSet.load(root / "base"), eps


def tree_hash(d: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(d.rglob("*")):
        h.update(str(p.relative_to(d)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def shifted(eps, gain: float, offset: np.ndarray) -> list:
    """Another 'session': angles and loads read with a gain and an offset, pose unchanged."""
    out = []
    for ep in eps:
        f = ep.features.copy()
        f[:, :4] = gain * f[:, :4] + offset
        out.append(dataclasses.replace(ep, features=f, name=ep.name + "-shift"))
    return out


def gamma_rmse(models: ModelSet, eps) -> float:
    pred = np.concatenate([models.measure(e.features)[0] for e in eps])
    return position_rmse_mm(pred, np.concatenate([e.pose for e in eps]))


def test_adapt_command_leaves_base_untouched_and_writes_a_checked_set(tmp_path):
    ModelSet.load(TINY).save(tmp_path / "base")        # a sealed current-format copy
    models = ModelSet.load(tmp_path / "base")
    new = synthetic_episodes(n=6, rows=40, seed=11)
    EpisodeStore(tmp_path / "new").write(new[:3])
    EpisodeStore(tmp_path / "report").write(new[3:])
    before = tree_hash(tmp_path / "base")
    res = adapt(AdaptCommandConfig(models=str(tmp_path / "base"), data=[str(tmp_path / "new")],
                                   out=str(tmp_path / "adapted"),
                                   report=[str(tmp_path / "report"), str(tmp_path / "new")],
                                   estimators=("observation",), progress=False,
                                   tuning=QUICKEST))
    assert tree_hash(tmp_path / "base") == before
    adapted = ModelSet.load(tmp_path / "adapted")          # every check of the format
    assert adapted.manifest["base"]["sha256"] == models.sha256
    assert adapted.envelope is not None
    assert adapted.calibration == models.calibration     # kept: calibrate=False here
    assert set(adapted.manifest["data"]["roles"]["adapt"]) == {e.content_hash for e in new[:3]}
    # the adaptation's own episodes are left out of the report
    assert res["report"]["episodes"] == 3 and res["adapt"]["held_out_episodes"] == 1
    assert res["adapt"]["selection"] == "leave-one-episode-out over 3 folds"


@pytest.mark.slow
def test_adapt_calibrates_on_the_held_out_episodes(base):
    _, models, _ = base
    adapted, info = adapt_set(models, synthetic_episodes(n=3, rows=50, seed=17),
                              AdaptConfig(strengths=(1.0,)))
    assert adapted.calibration["fitted_on"]["hashes"] == info["held_out"]
    assert info["calibrated_on"] == {"held_out": 1, "base": 0}


@pytest.mark.slow
def test_the_base_episodes_it_calibrates_on_are_left_out_of_evaluation(base):
    _, models, eps = base
    roles = models.manifest["data"]["roles"]
    pool = base_calibration_episodes(models, eps)
    assert {e.content_hash for e in pool} == set(roles["validation"]) | set(roles["test"])
    capped = base_calibration_episodes(models, eps, limit=len(roles["validation"]) + 1)
    assert set(roles["validation"]) < {e.content_hash for e in capped}
    assert len(capped) == len(roles["validation"]) + 1
    few = base_calibration_episodes(models, eps, limit=2)     # a large validation role is cut too
    assert {e.content_hash for e in few} == set(sorted(roles["validation"])[:2])
    assert roles["test"] and not set(roles["test"]) & models.training_hashes()
    new = synthetic_episodes(n=3, rows=50, seed=17)
    adapted, info = adapt_set(models, new, QUICKEST, pool)
    assert info["calibrated_on"] == {"held_out": 1, "base": len(pool)}
    assert set(roles["test"]) | {e.content_hash for e in new} <= adapted.training_hashes()


@pytest.mark.slow
def test_base_data_says_where_the_base_episodes_are(base, tmp_path):
    root, models, eps = base
    EpisodeStore(tmp_path / "base-data").write(eps)
    new = synthetic_episodes(n=3, rows=50, seed=19)
    EpisodeStore(tmp_path / "new").write(new)
    common = dict(models=str(root / "base"), data=[str(tmp_path / "new")], progress=False,
                  tuning=QUICKEST)
    res = adapt(AdaptCommandConfig(out=str(tmp_path / "a"), **common,
                                   base_data=[str(tmp_path / "base-data")]))
    roles = models.manifest["data"]["roles"]
    assert res["adapt"]["base_calibration_episodes"] == len(
        set(roles["validation"]) | set(roles["test"]))
    with pytest.raises(AdaptError, match="none of .*validation or test episodes is there"):
        adapt(AdaptCommandConfig(out=str(tmp_path / "b"), **common,
                                 base_data=[str(tmp_path / "new")]))
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_adapting_on_the_base_training_data_changes_predictions_little(base):
    _, models, eps = base
    train_hashes = set(models.manifest["data"]["roles"]["train"])
    own = [e for e in eps if e.content_hash in train_hashes][:4]
    adapted, _ = adapt_set(models, own, FAST)
    others = [e for e in eps if e.content_hash not in train_hashes]
    z0 = np.concatenate([models.measure(e.features)[0] for e in others])
    z1 = np.concatenate([adapted.measure(e.features)[0] for e in others])
    # the pull toward the base holds: predictions move by about a third of Γ's own error at
    # most, and its accuracy on episodes it never saw is within 5% of the base's
    moved = np.sqrt(np.mean(np.sum((z1[:, :2] - z0[:, :2]) ** 2, axis=1)))
    assert moved < 0.35 * gamma_rmse(models, others)
    assert gamma_rmse(adapted, others) < 1.05 * gamma_rmse(models, others)


@pytest.mark.slow
def test_synthetic_session_shift_is_recovered_with_three_episodes(base):
    _, models, eps = base
    fresh = synthetic_episodes(n=13, rows=70, seed=7)
    in_session = gamma_rmse(models, fresh[3:])
    session = shifted(fresh, 1.1, np.array([-0.005, 0.01, 10.0, -10.0]))
    zero_shot = gamma_rmse(models, session[3:])
    adapted, info = adapt_set(models, session[:3], FAST)
    after = gamma_rmse(adapted, session[3:])
    assert zero_shot > 1.5 * in_session       # the shift matters to the base
    # 3 episodes recover at least half of what the shift cost, on 10 episodes not given
    assert after < in_session + 0.5 * (zero_shot - in_session)
    assert info["summary"]["fitted_episodes"] == 2


def test_split_uses_all_but_a_quarter_and_at_least_one_held_out():
    eps = synthetic_episodes(n=10, rows=12, seed=3)
    fit, held = split_adaptation(eps[:3], AdaptConfig())
    assert (len(fit), len(held)) == (2, 1)
    fit, held = split_adaptation(eps, AdaptConfig())
    assert (len(fit), len(held)) == (8, 2)
    assert not {e.content_hash for e in fit} & {e.content_hash for e in held}
    assert split_adaptation(eps, AdaptConfig(seed=1))[1] != held


def test_one_held_out_episode_selects_by_leave_one_episode_out():
    """3 episodes (1 held out): 3 folds, each leaving one episode out, the held-out one's
    first; 10 episodes (2 held out): early stopping on them, no folds."""
    eps = synthetic_episodes(n=10, rows=12, seed=3)
    fit, held = split_adaptation(eps[:3], AdaptConfig())
    folds = selection_folds(fit, held, AdaptConfig())
    assert [v for _, v in folds][0] == held and len(folds) == 3
    for train_eps, val in folds:
        assert len(val) == 1 and val[0] not in train_eps and len(train_eps) == 2
    assert {v[0].content_hash for _, v in folds} == {e.content_hash for e in eps[:3]}
    fit, held = split_adaptation(eps, AdaptConfig())
    assert selection_folds(fit, held, AdaptConfig()) == []
    assert len(selection_folds(fit, held, AdaptConfig(min_selection_episodes=3))) == 10
    with pytest.raises(AdaptError, match="min_selection_episodes"):
        AdaptConfig(min_selection_episodes=-1)


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_bad_inputs_are_one_line_errors(tmp_path):
    models = ModelSet.load(TINY)
    new = synthetic_episodes(n=3, rows=30, seed=12)
    with pytest.raises(AdaptError) as exc:
        adapt_set(models, new[:1])
    assert "at least 2" in _one_line(exc)
    with pytest.raises(AdaptError) as exc:
        adapt_set(models, [dataclasses.replace(new[0], pose=None), new[1]])
    assert "no true pose" in _one_line(exc)
    EpisodeStore(tmp_path / "new").write(new)
    with pytest.raises(AdaptError) as exc:
        adapt(AdaptCommandConfig(models=str(TINY), data=[str(tmp_path / "new")],
                                 out=str(tmp_path / "out"), features=5, progress=False))
    assert "feature set 7, not 5" in _one_line(exc)
    with pytest.raises(AdaptError) as exc:
        adapt(AdaptCommandConfig(models=str(TINY), data=[str(tmp_path / "new")],
                                 out=str(TINY / "inside"), progress=False))
    _one_line(exc)
    assert not (tmp_path / "out").exists()


def test_an_unknown_report_estimator_is_refused_before_anything_is_written(tmp_path):
    new = synthetic_episodes(n=4, rows=30, seed=15)
    EpisodeStore(tmp_path / "new").write(new[:2])
    EpisodeStore(tmp_path / "report").write(new[2:])
    with pytest.raises(AdaptError) as exc:
        adapt(AdaptCommandConfig(models=str(TINY), data=[str(tmp_path / "new")],
                                 out=str(tmp_path / "out"), report=[str(tmp_path / "report")],
                                 estimators=("observation", "smoothr"), progress=False,
                                 tuning=QUICKEST))
    assert "unknown estimator 'smoothr'" in _one_line(exc)
    assert not (tmp_path / "out").exists()


def test_a_local_gp_adds_the_fitted_rows_to_its_neighbours(tmp_path):
    models = ModelSet.load(TINY.parent / "gp5")
    new = synthetic_episodes(n=3, rows=30, seed=13)
    adapted, info = adapt_set(models, new, QUICKEST)
    fitted = set(info["fitted"])
    assert info["observation"]["rows_added"] == sum(len(e) for e in new
                                                    if e.content_hash in fitted)
    assert info["observation"]["rows"] == models.observation._train_x.shape[0] + \
        info["observation"]["rows_added"]
    adapted.save(tmp_path / "gp")
    ModelSet.load(tmp_path / "gp")


def test_the_command_line_gives_one_line_errors(tmp_path, capsys):
    from hapticpose.cli import main

    EpisodeStore(tmp_path / "one").write(synthetic_episodes(n=1, rows=30, seed=14))
    code = main(["adapt", "--models", str(TINY), "--data", str(tmp_path / "one"),
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code != 0 and "at least 2" in err and len(err.splitlines()) == 1


def test_widened_envelope_covers_the_base_and_the_new_episodes():
    from hapticpose.estimation.adapt import widened_envelope
    from hapticpose.estimation.envelope import Envelope, fit_envelope

    old = synthetic_episodes(n=6, rows=40, seed=15)
    new = shifted(synthetic_episodes(n=3, rows=40, seed=16), 1.0, np.array([0.3, 0.3, 50, 50]))
    base, fresh = fit_envelope(old), fit_envelope(new)
    env = Envelope.from_dict(widened_envelope(base, new))        # a valid envelope
    assert np.all(env.low <= np.minimum(base["low"], fresh["low"]))
    assert np.all(env.high >= np.maximum(base["high"], fresh["high"]))
    rows = np.concatenate([e.features for e in old + new])
    assert np.all((rows >= env.low) & (rows <= env.high))
    pooled = np.concatenate([e.pose for e in old + new])
    np.testing.assert_allclose(env.pose_mean[:2], pooled[:, :2].mean(axis=0), atol=1e-6)
