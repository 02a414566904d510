"""Builders of small published-format pickles for the data-layer tests."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np


def published_payload(rows: int = 20, seed: int = 0, reason: str = "drop") -> dict:
    """A dict shaped like one published episode (observation (T, 12), action, time, ...)."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((rows, 12))
    obs[:, 0] = 0.001 * rng.standard_normal(rows)
    obs[:, 1] = 0.14 + 0.001 * rng.standard_normal(rows)
    obs[:, 2] = np.linspace(0.0, 0.3, rows)
    obs[:, 3:5] = 0.2 + 0.01 * rng.random((rows, 2))
    obs[:, 5:7] = rng.integers(-90, 90, (rows, 2))
    obs[:, 7:9] = rng.integers(-20, 60, (rows, 2))
    obs[:, 9:12] = [0.12, 0.18, 80.0]
    time = (30.0 + 0.11 * np.arange(rows))[:, None]
    return {
        "observation": obs, "next_observation": np.roll(obs, -1, axis=0),
        "action": rng.uniform(-0.015, 0.02, (rows, 2)), "time": time,
        "target_pos": 0.2 + 0.01 * rng.random((rows, 2)), "success": False, "reason": reason,
    }


def write_published(root: Path, obj: str, plan: int, name: str, payload: dict) -> Path:
    """Write ``payload`` as ``root/rollout_plans/obj/plan<k>/transition/name.pickle``.

    Pickle protocol 2.
    """
    path = root / "rollout_plans" / obj / f"plan{plan}" / "transition" / f"{name}.pickle"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(payload, protocol=2))
    return path
