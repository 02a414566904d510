"""``hapticpose smooth``: one logged episode file → smoothed trajectory npz (fake models)."""

import numpy as np
from conftest import episode_from_synthetic

from hapticpose.cli import main
from hapticpose.data.store import write_episode_file


def test_smooth_writes_the_trajectory(tmp_path, synthetic, fake_models, monkeypatch, capsys):
    import hapticpose.estimation.models as models_module

    monkeypatch.setattr(models_module.ModelSet, "load", classmethod(lambda cls, d: fake_models))
    log = write_episode_file(tmp_path / "ep.npz", episode_from_synthetic(synthetic))
    out = tmp_path / "smoothed.npz"
    assert main(["smooth", str(log), "--models", str(tmp_path / "models"), "--out", str(out)]) == 0
    data = np.load(out, allow_pickle=False)
    assert data["mean"].shape == (len(synthetic.s), 3)
    assert data["cov"].shape == (len(synthetic.s), 3, 3)
    np.testing.assert_allclose(data["time"], synthetic.time)
    assert "smoothed 300 rows" in capsys.readouterr().err


def test_smooth_missing_file_is_a_one_line_error(tmp_path, capsys):
    assert main(["smooth", str(tmp_path / "nope.npz"), "--models", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such episode file" in err[0]
