"""The session alignment as the commands apply it.

The set's stored reference, ``--align-session``.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.data import EpisodeStore, load_episodes
from hapticpose.estimation.alignment import (
    AlignmentError,
    align_episodes,
    first_row_mean,
    models_reference,
)
from hapticpose.estimation.envelope import Envelope, EnvelopeError, fit_envelope
from hapticpose.estimation.episode_runs import EpisodeTask, _task_episode
from hapticpose.estimation.models import ModelSet
from tests.models.synth import synthetic_episodes, train_synthetic_set

#: A new session's pads: the FlX readings shifted (published units), the rest unchanged.
SESSION_SHIFT = np.array([0.0, 0.0, 0.0, 0.0, 30.0, -20.0])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(root, models dir, episodes): a 16-episode synthetic store, an MLP set, a shifted store."""
    root = tmp_path_factory.mktemp("align")
    eps = synthetic_episodes(n=16, rows=30, seed=5)
    EpisodeStore(root / "shifted").write(align_episodes(eps, SESSION_SHIFT))
    _, models = train_synthetic_set(root, eps, seed=1, extra=("--no-stream-gamma",))
    return root, models, eps


def test_train_stores_the_training_roles_mean_first_row(trained):
    _, models, eps = trained
    ms = ModelSet.load(models)
    train = set(ms.manifest["data"]["roles"]["train"])
    expected = first_row_mean([e for e in eps if e.content_hash in train])
    np.testing.assert_allclose(models_reference(ms), expected, rtol=1e-12)


def test_evaluate_align_session_undoes_a_pad_shift(trained, tmp_path):
    root, models, _ = trained

    def run(data: str, align: bool) -> dict:
        out = tmp_path / f"{data}-{align}.json"
        args = ["evaluate", "--models", str(models), "--data", str(root / data),
                "--estimators", "observation,pf", "--json", str(out)]
        assert main(args + (["--align-session"] if align else [])) == 0
        return json.loads(out.read_text())

    plain, shifted = run("eps", True), run("shifted", True)
    np.testing.assert_allclose(np.subtract(shifted["session_offset"], plain["session_offset"]),
                               -SESSION_SHIFT, atol=1e-9)
    for name in ("observation", "pf"):
        for key in ("position_rmse_mm", "coverage95", "nees"):
            assert shifted["results"][name][key] == pytest.approx(plain["results"][name][key],
                                                                  rel=1e-6, abs=1e-9)
    unaligned = run("shifted", False)
    assert "session_offset" not in unaligned
    assert unaligned["results"]["observation"]["position_rmse_mm"] != pytest.approx(
        shifted["results"]["observation"]["position_rmse_mm"], rel=1e-3)


def test_a_worker_applies_the_offset_to_the_episode_it_reads(trained):
    root, models, _ = trained
    ep = load_episodes([str(root / "shifted")]).episodes[0]
    offset = -SESSION_SHIFT
    task = EpisodeTask(str(models), "observation", ep.source, ep.content_hash, False, 0,
                       tuple(offset))
    read = _task_episode(task)                       # read from the file, as a worker does
    np.testing.assert_allclose(read.features, ep.features + offset, atol=1e-12)
    in_process = _task_episode(EpisodeTask(str(models), "observation", ep.source,
                                           ep.content_hash, False, 0, tuple(offset), ep))
    np.testing.assert_array_equal(in_process.features, read.features)


def test_a_set_without_a_reference_gives_a_one_line_error(trained):
    ms = ModelSet.load(trained[1])
    ms.envelope = {k: v for k, v in copy.deepcopy(ms.envelope).items() if k != "start_mean"}
    with pytest.raises(AlignmentError, match="models upgrade") as err:
        models_reference(ms, "DIR")
    assert "\n" not in str(err.value) and str(err.value).startswith("DIR:")


def test_the_envelope_reads_start_mean_optionally_and_checks_it():
    env = fit_envelope(synthetic_episodes(n=3, rows=10, seed=2))
    assert Envelope.from_dict(env).start_mean.shape == (6,)
    assert Envelope.from_dict({**env, "start_mean": None}).start_mean is None
    older = {k: v for k, v in env.items() if k != "start_mean"}
    assert Envelope.from_dict(older).start_mean is None
    for bad in ([1.0] * 5, [float("nan")] * 6, "x"):
        with pytest.raises(EnvelopeError, match="start_mean"):
            Envelope.from_dict({**env, "start_mean": bad})


def test_smooth_align_session_undoes_a_pad_shift_and_records_it(trained, tmp_path):
    root, models, _ = trained

    def run(data: str, align: bool) -> dict:
        out = tmp_path / f"{data}-{align}"
        args = ["smooth", str(root / data), "--models", str(models), "--out", str(out)]
        assert main(args + (["--align-session"] if align else [])) == 0
        files = sorted(out.rglob("*.smoothed.npz"))
        assert len(files) == 16
        with np.load(files[0], allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    plain, shifted = run("eps", True), run("shifted", True)
    np.testing.assert_allclose(shifted["session_offset"] - plain["session_offset"],
                               -SESSION_SHIFT, atol=1e-9)
    np.testing.assert_allclose(shifted["mean"], plain["mean"], rtol=1e-6, atol=1e-6)
    unaligned = run("shifted", False)
    assert "session_offset" not in unaligned
    assert not np.allclose(unaligned["mean"], shifted["mean"], atol=1e-3)


def test_smooth_align_session_needs_the_session_not_one_log(trained, tmp_path, capsys):
    root, models, _ = trained
    one = sorted((root / "eps").rglob("*.npz"))[0]
    rc = main(["smooth", str(one), "--models", str(models), "--align-session",
               "--out", str(tmp_path / "one.npz")])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "whole session" in err and "\n" not in err


def test_a_worker_refuses_a_file_whose_content_changed(trained):
    from hapticpose.estimation.episode_runs import worker_episode
    from hapticpose.estimation.smooth_many import SmoothRunError

    root, _, _ = trained
    ep = load_episodes([str(root / "eps")]).episodes[0]
    with pytest.raises(SmoothRunError, match="different content") as err:
        worker_episode(ep.source, "0" * 64, None, None, SmoothRunError)
    assert "\n" not in str(err.value) and ep.source in str(err.value)
    assert worker_episode(ep.source, ep.content_hash, None, None).content_hash == ep.content_hash


def test_estimate_align_session_writes_the_offset_into_the_npz(trained, tmp_path):
    root, models, _ = trained
    out = tmp_path / "est.npz"
    assert main(["estimate", "--models", str(models), "--data", str(root / "shifted"),
                 "--estimator", "observation", "--align-session", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        offset = z["session_offset"]
    ms = ModelSet.load(models)
    shifted = load_episodes([str(root / "shifted")]).episodes
    expected = np.zeros(6)
    expected[4:] = models_reference(ms)[4:] - first_row_mean(shifted)[4:]   # F1, F2 only
    np.testing.assert_allclose(offset, expected, atol=1e-9)
