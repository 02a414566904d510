"""Choosing MPC-cov's stop constants by code, on reaches of other seeds than the reported ones.

MPC-cov's actions do not depend on its stop rule, so one run per goal without any stop (the reach
goes on until the step budget, a drop or an overload) holds every candidate rule's outcome: the
rule stops at the first step it fires (`stop_step`), and the reach's result is the true position
there — or a failure if the object dropped first. `choose_stop_rule` scores a grid of rules on
such runs and keeps the best (most successes, then fewest drops, then the lowest mean true error);
`pool_scored_rows` makes one choice from the tables of several model sets (one default serves
them all). A constant that changes the actions (MPPI's temperature) cannot be scored that way:
each of its values gets runs of its own, and its rows carry the value (``temperature``), so that
the value and the rule are chosen together.
`benchmarks/tune_mpc_cov.py` runs it on simulated goals and prints the table.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from hapticpose.control.base import Controller
from hapticpose.control.costs import region95_inside
from hapticpose.control.runner import ReachOutcome


@dataclass(frozen=True)
class StopRule:
    """MPC-cov's stop constants (`MPCCovConfig` holds the same names and defaults).

    Attributes:
        tolerance_mm: goal radius (the success criterion).
        region_margin_mm: stop when the 95% region fits in ``tolerance_mm − region_margin_mm``.
        stop_mean_mm: or when the mean is this close and the expected error has stalled ...
        patience: ... for this many steps ...
        min_improvement_mm2: ... by less than this.
    """

    tolerance_mm: float = 4.0
    region_margin_mm: float = 1.0
    stop_mean_mm: float = 1.0
    patience: int = 8
    min_improvement_mm2: float = 0.25


def expected_sq_error_mm2(mean: np.ndarray, cov: np.ndarray, goal_mm: np.ndarray) -> float:
    """E‖p − p_g‖² (mm²) of the true position p under the belief N(mean, cov): d² + tr Σ_pos."""
    d = np.asarray(mean, dtype=np.float64)[:2] - np.asarray(goal_mm, dtype=np.float64)
    return float(d @ d + np.trace(np.asarray(cov, dtype=np.float64)[:2, :2]))


def expected_error_stalled(history_mm2: Sequence[float], patience: int,
                           min_improvement_mm2: float) -> bool:
    """Whether the last ``patience`` expected errors all failed to beat the best before them.

    ``history_mm2``: e_t of every step so far, oldest first. False while there are not more than
    ``patience`` entries.
    """
    if len(history_mm2) <= patience:
        return False
    best_before = min(history_mm2[:-patience])
    return min(history_mm2[-patience:]) > best_before - min_improvement_mm2


def rule_fires(rule: StopRule, history_mm2: Sequence[float], mean: np.ndarray, cov: np.ndarray,
               goal_mm: np.ndarray) -> bool:
    """MPC-cov's stop test at one step (``history_mm2`` already holds this step's e_t)."""
    if region95_inside(mean, cov, goal_mm, rule.tolerance_mm - rule.region_margin_mm):
        return True
    d = float(np.hypot(*(np.asarray(mean)[:2] - np.asarray(goal_mm)[:2])))
    return d <= rule.stop_mean_mm and expected_error_stalled(
        history_mm2, rule.patience, rule.min_improvement_mm2)


def stop_step(rule: StopRule, mean: np.ndarray, cov: np.ndarray, goal_mm: np.ndarray
              ) -> int | None:
    """First step t at which ``rule`` stops a reach with beliefs (T, 3) / (T, 3, 3), or None."""
    history: list[float] = []
    for t in range(len(mean)):
        history.append(expected_sq_error_mm2(mean[t], cov[t], goal_mm))
        if rule_fires(rule, history, mean[t], cov[t], goal_mm):
            return t
    return None


def outcome_under(rule: StopRule, run: ReachOutcome) -> tuple[bool, bool, float]:
    """(success, dropped, true error mm) of a stop-free ``run`` had ``rule`` stopped it."""
    t = stop_step(rule, run.mean, run.cov, run.goal_mm)
    if t is None:
        t = len(run.true_pose) - 1
        dropped = run.dropped
    else:
        dropped = False
    err = float(np.hypot(*(run.true_pose[t, :2] - run.goal_mm)))
    return (not dropped) and err <= run.tolerance_mm, dropped, err


def rule_grid(**values: Sequence) -> list[StopRule]:
    """Every combination of the given `StopRule` fields (the others at their defaults)."""
    keys = list(values)
    return [StopRule(**dict(zip(keys, combo, strict=True)))
            for combo in itertools.product(*(values[k] for k in keys))]


#: The scores of a row of `choose_stop_rule`; every other field of a row is part of its key.
SCORE_FIELDS = ("success_rate", "drops", "goal_error_mm")


def choose_stop_rule(runs: Sequence[ReachOutcome], grid: Sequence[StopRule],
                     temperature: float | None = None) -> tuple[StopRule, list[dict]]:
    """The best rule of ``grid`` on stop-free ``runs``, and one scored row per rule.

    ``temperature``: the MPPI temperature the runs were made with, written into every row (the
    runs of several temperatures are then scored apart and their rows pooled into one choice,
    `best_scored_row`).
    """
    if not runs or not grid:
        raise ValueError("choose_stop_rule needs runs and a non-empty grid")
    extra = {} if temperature is None else {"temperature": float(temperature)}
    rows = []
    for rule in grid:
        res = [outcome_under(rule, r) for r in runs]
        rows.append({**asdict(rule), **extra,
                     "success_rate": float(np.mean([s for s, _, _ in res])),
                     "drops": int(sum(d for _, d, _ in res)),
                     "goal_error_mm": float(np.mean([e for _, _, e in res]))})
    return grid[_best_row(rows)], rows


def best_scored_row(rows: Sequence[dict]) -> dict:
    """The best of scored rows (most successes, then fewest drops, then the lowest error)."""
    if not rows:
        raise ValueError("best_scored_row needs at least one row")
    return rows[_best_row(rows)]


def rule_of(row: dict) -> StopRule:
    """The `StopRule` a scored row holds."""
    return StopRule(**{f: row[f] for f in asdict(StopRule())})


def _best_row(rows: Sequence[dict]) -> int:
    """Index of the best scored row: most successes, then fewest drops, then lowest error."""
    return max(range(len(rows)), key=lambda i: (rows[i]["success_rate"], -rows[i]["drops"],
                                                -rows[i]["goal_error_mm"]))


def pool_scored_rows(tables: Sequence[tuple[Sequence[dict], int]]
                     ) -> tuple[dict, list[dict]]:
    """One choice over several `choose_stop_rule` tables (other model sets, other seeds).

    Args:
        tables: ``(rows, runs)`` per table, ``rows`` as `choose_stop_rule` returns them over
            the same grid (rules, and temperatures where the rows carry one) and ``runs`` the
            number of reaches each row was scored on.

    Returns:
        The best pooled row (success rate and error weighted by reaches, drops summed, the
        order of `best_scored_row`; `rule_of` gives its rule) and the pooled rows.

    Raises:
        ValueError: no tables, or tables over different grids.
    """
    if not tables:
        raise ValueError("pool_scored_rows needs at least one table")
    fields = [f for f in tables[0][0][0] if f not in SCORE_FIELDS] if tables[0][0] else []
    keyed = [{tuple(r.get(f) for f in fields): r for r in rows} for rows, _ in tables]
    if any(k.keys() != keyed[0].keys() for k in keyed) or \
            any(set(r) - set(SCORE_FIELDS) != set(fields) for rows, _ in tables for r in rows):
        raise ValueError("pool_scored_rows: the tables score different grids")
    total = sum(n for _, n in tables)
    rows = []
    for key in keyed[0]:
        parts = [(k[key], n) for k, (_, n) in zip(keyed, tables, strict=True)]
        rows.append({**dict(zip(fields, key, strict=True)),
                     "success_rate": sum(r["success_rate"] * n for r, n in parts) / total,
                     "drops": int(sum(r["drops"] for r, _ in parts)),
                     "goal_error_mm": sum(r["goal_error_mm"] * n for r, n in parts) / total})
    return best_scored_row(rows), rows


class NeverDone(Controller):
    """A controller with its stop switched off (the stop-free runs `choose_stop_rule` scores)."""

    def __init__(self, inner: Controller):
        self.inner = inner

    def reset(self, goal_mm: np.ndarray, glance: np.ndarray | None = None) -> None:
        """See `Controller.reset`."""
        self.inner.reset(goal_mm, glance)

    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """See `Controller.act`."""
        return self.inner.act(features, mean, cov)

    def prepare(self, features: np.ndarray) -> None:
        """See `Controller.prepare`."""
        self.inner.prepare(features)

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """Never."""
        return False
