"""Export and convert back on real published episodes (skips without the shared dataset)."""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.data import EpisodeStore, load_episodes
from tests.interop.conftest import write_estimate_npz
from tests.interop.test_export import parse_tum


@pytest.mark.realdata
def test_real_episodes_round_trip_through_tum_and_mcap(real_data_dir, tmp_path, capsys):
    plan = sorted((real_data_dir / "rollout_plans" / "cyl30").rglob("plan*"))[0]
    episodes = load_episodes([plan]).episodes[:3]
    npz = tmp_path / "est.npz"
    arrays = write_estimate_npz(npz, episodes)
    assert main(["export", str(npz), "--format", "tum", "--out", str(tmp_path / "tum")]) == 0
    assert main(["export", str(npz), "--format", "mcap", "--out", str(tmp_path / "mcap")]) == 0
    assert main(["data", "convert", str(tmp_path / "mcap"), "--out", str(tmp_path / "st")]) == 0
    back = {ep.name: ep for ep in EpisodeStore(tmp_path / "st").load()}
    off = arrays["offsets"]
    for e, ep in enumerate(episodes):
        got = back[ep.name]
        np.testing.assert_allclose(got.time, ep.time, atol=1e-9)
        np.testing.assert_array_equal(got.features, ep.features)
        np.testing.assert_array_equal(got.action, ep.action)
        np.testing.assert_allclose(got.pose[:, :2], ep.pose[:, :2], atol=1e-9)
        stem = f"{e:04d}_{ep.source.rsplit('/', 1)[-1].rsplit('.', 1)[0]}"
        truth = parse_tum(tmp_path / "tum" / f"{stem}.truth.tum")
        np.testing.assert_allclose(truth[:, 1:3] * 1000, ep.pose[:, :2], atol=1e-9)
        est = parse_tum(tmp_path / "tum" / f"{stem}.tum")
        np.testing.assert_allclose(est[:, 1:3] * 1000, arrays["mean"][off[e]:off[e + 1], :2],
                                   atol=1e-9)
