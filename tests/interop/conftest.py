"""Fixtures of the interop tests: a few episodes on disk and an estimate npz of them."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from hapticpose.data import Episode, load_episodes, write_episode_file
from tests.data.fakes import published_payload, write_published


def synthetic_episode(rows: int = 30, seed: int = 0, pose: bool = True, name: str = "syn",
                      setpoint: bool = True) -> Episode:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.08, 0.14, rows))
    return Episode(name=name, object="cyl30", time=t - t[0],
                   features=np.column_stack([0.2 + 0.01 * rng.random((rows, 2)),
                                             rng.integers(-90, 90, (rows, 2)),
                                             rng.integers(-20, 60, (rows, 2))]),
                   action=rng.uniform(-0.015, 0.02, (rows, 2)),
                   pose=np.column_stack([rng.normal(0, 5, rows), 140 + rng.normal(0, 5, rows),
                                         rng.uniform(-np.pi, np.pi, rows)]) if pose else None,
                   setpoint=0.2 + 0.01 * rng.random((rows, 2)) if setpoint else None,
                   end_reason="drop", settings={"motor_offset_1": 0.12, "closing_load": 80.0},
                   plan="plan3")


def write_estimate_npz(path: Path, episodes: list[Episode], seed: int = 1) -> dict:
    """An npz laid out as `hapticpose estimate` writes it, with random means and covariances."""
    rng = np.random.default_rng(seed)
    n = sum(len(e) for e in episodes)
    a = rng.normal(size=(n, 3, 3)) * np.array([2.0, 2.0, 0.05])[:, None]
    arrays = {
        "source": np.array([e.source for e in episodes]),
        "offsets": np.concatenate([[0], np.cumsum([len(e) for e in episodes])]).astype(np.int64),
        "time": np.concatenate([e.time for e in episodes]),
        "mean": np.column_stack([rng.normal(0, 10, n), rng.normal(140, 10, n),
                                 rng.uniform(-np.pi, np.pi, n)]),
        "cov": a @ a.transpose(0, 2, 1),
        "gated": np.zeros(n, dtype=bool),
    }
    if any(e.pose is not None for e in episodes):
        arrays["truth"] = np.concatenate([e.pose if e.pose is not None
                                          else np.full((len(e), 3), np.nan) for e in episodes])
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())
    return arrays


@pytest.fixture
def estimate_case(tmp_path):
    """Two published pickles and a store episode without a pose, and their estimate npz."""
    root = tmp_path / "data"
    write_published(root, "cyl30", 1, "states_a_itr_0", published_payload(25, seed=0))
    write_published(root, "cyl30", 2, "states_b_itr_1", published_payload(18, seed=1))
    write_episode_file(root / "store_c.npz", synthetic_episode(22, seed=2, pose=False, name="c"))
    episodes = load_episodes([root]).episodes
    assert len(episodes) == 3
    npz = tmp_path / "est.npz"
    arrays = write_estimate_npz(npz, episodes)
    return npz, episodes, arrays
