"""Synthetic episodes with a known feature → pose map, for fast learned-model tests."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hapticpose.data.episode import Episode


def true_pose(features: np.ndarray) -> np.ndarray:
    """The known answer: x, y linear in (q1, q2, L1), θ = F1 / 40 (crosses ±π when |F1| > 126)."""
    x = 200.0 * (features[:, 0] - 0.25) + 0.05 * features[:, 2]
    y = 130.0 + 100.0 * (features[:, 1] - 0.25)
    theta = features[:, 4] / 40.0
    return np.column_stack([x, y, (theta + np.pi) % (2 * np.pi) - np.pi])


def synthetic_episodes(n: int = 24, rows: int = 80, seed: int = 0, object_name: str = "synth",
                       big_theta: bool = False) -> list[Episode]:
    """``n`` random-walk episodes whose pose is `true_pose` of the features."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        start = np.array([0.25, 0.25, -60.0, 60.0, 0.0, 40.0]) + rng.normal(
            0, [0.03, 0.03, 15.0, 15.0, 30.0 if not big_theta else 90.0, 10.0])
        steps = rng.normal(0, [0.003, 0.003, 2.0, 2.0, 2.0, 2.0], size=(rows, 6))
        feats = start + np.cumsum(steps, axis=0)
        action = np.column_stack([np.diff(feats[:, 0], append=feats[-1, 0]),
                                  np.diff(feats[:, 1], append=feats[-1, 1])])
        eps.append(Episode(name=f"{object_name}/ep{i}", object=object_name,
                           time=np.arange(rows) * 0.1, features=feats, action=action,
                           pose=true_pose(feats), end_reason="drop" if i % 2 else "load",
                           plan=f"plan{i % 4}"))
    return eps


def train_synthetic_set(root: Path, episodes: Sequence[Episode], *, seed: int,
                        extra: Sequence[str] = ()) -> tuple[Path, Path]:
    """``(store, models)``: ``episodes`` written as a store at ``root/eps`` and a quick MLP set
    (feature set 7, 2 epochs, one torch thread) trained on it by ``hapticpose train`` at
    ``root/models``; ``extra`` are more ``train`` arguments."""
    import torch

    from hapticpose.cli import main
    from hapticpose.data import EpisodeStore

    torch.set_num_threads(1)
    store, models = root / "eps", root / "models"
    EpisodeStore(store).write(list(episodes))
    assert main(["train", "--data", str(store), "--features", "7", "--observation", "mlp",
                 "--epochs", "2", "--seed", str(seed), *extra, "--out", str(models)]) == 0
    return store, models
