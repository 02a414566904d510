"""What the calibration A/B benchmarks share: a set's split of its labelled episodes, the columns.

`start_spread.py` and `lookahead.py` each fit a set's calibration two ways on its validation
role and score both on its test role; this module loads the set and the episodes of each role
and prints a score row.
"""

from __future__ import annotations

import argparse
import warnings
from collections.abc import Callable
from typing import Any

from hapticpose.data.loader import load_episodes
from hapticpose.estimation.calibration import POPULATION_ROLES
from hapticpose.estimation.models import ModelSet

ESTIMATORS = ("pf", "fixed-lag", "smoother")
COLUMNS = (("position_rmse_mm", "RMSE mm"), ("coverage95", "cov95"),
           ("coverage95_position", "pos"), ("coverage95_orientation", "θ"), ("nees", "NEES"),
           ("loglik", "loglik"), ("sigma_spearman", "σ ρ"),
           ("sigma_ratio_top_bottom_fifth", "σ top/bottom"))


def arguments(description: str,
              extra: Callable[[argparse.ArgumentParser], None] | None = None
              ) -> argparse.Namespace:
    """``--models``, ``--data``, ``--glance``, ``--seed``, ``--json``, and what ``extra`` adds."""
    ap = argparse.ArgumentParser(description=description)
    if extra is not None:
        extra(ap)
    ap.add_argument("--models", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--glance", action="store_true", help="score with the true first pose")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures to this file")
    return ap.parse_args()


def load_split(args: argparse.Namespace) -> tuple[Any, dict[str, list], list, bool]:
    """``(models, episodes by role, population, glance)`` of ``--models`` on ``--data``.

    The population is the train, critic and validation roles (never the test role); glance is
    whether the test episodes are scored with the true first pose.
    """
    warnings.simplefilter("ignore", UserWarning)
    models = ModelSet.load(args.models)
    roles = (models.manifest.get("data") or {}).get("roles") or {}
    missing = [r for r in (*POPULATION_ROLES, "test") if not roles.get(r)]
    if missing:
        raise SystemExit(f"{args.models}: the manifest records no {', '.join(missing)} role")
    episodes = [ep for ep in load_episodes(args.data).episodes if ep.pose is not None]
    by_role = {r: [ep for ep in episodes if ep.content_hash in set(h)] for r, h in roles.items()}
    population = [ep for r in POPULATION_ROLES for ep in by_role[r]]
    return models, by_role, population, args.glance or bool(models.feature_set.glance)


def score_row(label: str, metrics: dict, width: int = 10) -> str:
    """One printed row of `COLUMNS`."""
    return f"{label:<{width}}" + "".join(f"{metrics[k]:>13.3f}" for k, _ in COLUMNS)


def score_estimators(models: Any, episodes: list, glance: bool, seed: int,
                     names: tuple[str, ...] = ESTIMATORS, label: str = "{name}",
                     width: int = 10) -> dict[str, dict]:
    """Run each estimator of ``names`` on ``episodes``, print its score row, return the metrics.

    ``label`` is formatted with ``name`` for the printed row.
    """
    from hapticpose.estimation.episode_runs import build_estimator, run_estimator
    from hapticpose.estimation.evaluation import score

    out = {}
    for name in names:
        metrics = score(run_estimator(build_estimator(name, models, seed), episodes, glance,
                                      name), episodes)
        out[name] = metrics
        print(score_row(label.format(name=name), metrics, width), flush=True)
    return out
