"""hapticpose: haptic-only object pose estimation and control for underactuated hands.

The few names a user needs, importable from here; each is loaded on first use, so
``import hapticpose`` imports neither torch nor gtsam nor mujoco::

    from hapticpose import ModelSet, load_episodes, make_estimator

    models = ModelSet.load("models/cyl30")
    smoother = make_estimator("smoother", models)
    trajectory = smoother.estimate(load_episodes("recordings/").episodes[0])
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name → the module that defines it
_EXPORTS = {
    "Episode": "hapticpose.data",
    "EpisodeStore": "hapticpose.data",
    "load_episodes": "hapticpose.data",
    "read_episode_file": "hapticpose.data",
    "HapticposeError": "hapticpose.errors",
    "ModelSet": "hapticpose.estimation.models",
    "ESTIMATORS": "hapticpose.estimation.registry",
    "make_estimator": "hapticpose.estimation.registry",
    "Trajectory": "hapticpose.estimation.trajectory",
    "FusionConfig": "hapticpose.estimation.fusion",
    "TrainConfig": "hapticpose.estimation.training",
    "train": "hapticpose.estimation.training",
    "EvaluateConfig": "hapticpose.estimation.evaluation",
    "evaluate": "hapticpose.estimation.evaluation",
    "score": "hapticpose.estimation.evaluation",
    "summarize_errors": "hapticpose.estimation.metrics",
    "provenance": "hapticpose.provenance",
}

#: `_EXPORTS`'s names written out (not ``["__version__", *_EXPORTS]``) so a linter sees the
#: ``TYPE_CHECKING`` imports below as re-exports; tests/test_public_api.py keeps the two equal.
__all__ = [
    "__version__",
    "Episode",
    "EpisodeStore",
    "load_episodes",
    "read_episode_file",
    "HapticposeError",
    "ModelSet",
    "ESTIMATORS",
    "make_estimator",
    "Trajectory",
    "FusionConfig",
    "TrainConfig",
    "train",
    "EvaluateConfig",
    "evaluate",
    "score",
    "summarize_errors",
    "provenance",
]

if TYPE_CHECKING:
    from hapticpose.data import Episode, EpisodeStore, load_episodes, read_episode_file
    from hapticpose.errors import HapticposeError
    from hapticpose.estimation.evaluation import EvaluateConfig, evaluate, score
    from hapticpose.estimation.fusion import FusionConfig
    from hapticpose.estimation.metrics import summarize_errors
    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.registry import ESTIMATORS, make_estimator
    from hapticpose.estimation.training import TrainConfig, train
    from hapticpose.estimation.trajectory import Trajectory
    from hapticpose.provenance import provenance


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'hapticpose' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
