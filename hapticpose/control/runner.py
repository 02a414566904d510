"""Closed-loop goal reaching: grasp, estimate online, act until done/budget/drop, score the truth.

One reach: ``hand.grasp()``, then per step the online estimator fuses the sample, the controller
(fed by the estimator's belief) picks an action, the hand applies it. The reach ends when the
controller says it is done, the step budget runs out, or the object drops / overloads
(`EpisodeEnded`; counted as a failure). Success = the TRUE final position within 4 mm of the goal.

Goals ("random reachable goals from the workspace the collected data covers"): for a reach that
starts at true position p_0, a displacement d is drawn from the displacements p_t − p_0 observed
inside the workspace episodes (e.g. the training episodes from ``sim collect``), restricted to
``goal_min_mm ≤ ‖d‖ ≤ goal_max_mm``; the goal p_0 + d is accepted only if positions of at least
``min_episodes`` different episodes lie within ``coverage_mm`` of it (a spot that a single random
episode reached once is the fringe of the data, not covered workspace: on sim cyl30 such goals sat
at the workspace's far y edge, where Γ extrapolates and no controller got there). So every goal is
a move the random-action data made from a comparable grasp, inside the covered workspace. The true
start is used only to place the goal, never by a haptic controller.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field

import numpy as np

from hapticpose.control.base import Controller
from hapticpose.data.episode import Episode
from hapticpose.drivers.base import EpisodeEnded, Hand
from hapticpose.errors import HapticposeError


class ReachError(HapticposeError):
    """A closed-loop run cannot be set up (no workspace data, no true pose, ...)."""


#: A load within this fraction of the load band's width from one of its edges (or beyond it)
#: counts as "at the band" in `load_band_share`.
LOAD_BAND_EDGE_FRACTION = 0.1


@dataclass
class ReachOutcome:
    """One reach.

    Attributes:
        goal_mm: (2,) goal.
        true_pose: (T, 3) true pose at every step, from the grasp on; (0, 3) on a hand
            that does not know it (the real hand: nothing to score against).
        mean: (T, 3) estimator mean at every step.
        cov: (T, 3, 3) estimator covariance.
        actions: (T-1, 2) applied actions.
        end: ``done`` (controller stopped), ``budget``, ``drop`` or ``load``.
        ms_per_step: mean wall time of estimator update + controller decision.
        tolerance_mm: success radius.
        features: (T, 6) the feature rows the hand reported, from the grasp on.
    """

    goal_mm: np.ndarray
    true_pose: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    actions: np.ndarray
    end: str
    ms_per_step: float
    tolerance_mm: float = 4.0
    features: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))

    @property
    def dropped(self) -> bool:
        """The object fell or the hand overloaded."""
        return self.end in ("drop", "load")

    @property
    def scored(self) -> bool:
        """Whether the true pose is known (the simulator), so that the reach can be scored."""
        return len(self.true_pose) > 0

    def _truth(self) -> np.ndarray:
        if not self.scored:
            raise ReachError("this reach ran on a hand without a true pose: only the estimate's "
                             "distance to the goal is known (estimated_goal_error_mm)")
        return self.true_pose

    @property
    def goal_error_mm(self) -> float:
        """True final distance to the goal (mm)."""
        return float(np.hypot(*(self._truth()[-1, :2] - self.goal_mm)))

    @property
    def start_error_mm(self) -> float:
        """True initial distance to the goal (mm)."""
        return float(np.hypot(*(self._truth()[0, :2] - self.goal_mm)))

    @property
    def path_length_mm(self) -> float:
        """Length of the true position path (mm)."""
        return float(np.hypot(*np.diff(self._truth()[:, :2], axis=0).T).sum())

    @property
    def estimated_goal_error_mm(self) -> float:
        """Final distance of the estimate's mean to the goal (mm).

        What a hand without a true pose knows of the outcome.
        """
        return float(np.hypot(*(self.mean[-1, :2] - self.goal_mm)))

    @property
    def success(self) -> bool:
        """Not dropped and the true final position within the tolerance."""
        return (not self.dropped) and self.goal_error_mm <= self.tolerance_mm


def run_reach(hand: Hand, controller: Controller, estimator, goal_mm: np.ndarray, *,
              max_steps: int = 150, use_glance: bool = False, tolerance_mm: float = 4.0,
              first_sample=None, glance: np.ndarray | None = None) -> ReachOutcome:
    """Run one reach on a hand that has already grasped (``first_sample``) or will grasp now.

    Args:
        hand: the hand. One that knows its true pose (the simulator) is scored against it; one
            that does not (the real hand) gets an outcome with an empty ``true_pose``.
        controller: any `Controller`.
        estimator: an online `hapticpose.estimation.base.Filter`; one with ``submit`` /
            ``collect`` (`EstimatorProcess`) updates while the controller `prepare`s.
        goal_mm: (2,) goal.
        max_steps: step budget.
        use_glance: give the estimator and controller the true pose at the grasp (feature sets
            8/9: the paper's initial glance); needs a hand that knows it.
        tolerance_mm: success radius.
        first_sample: the grasp's `HapticSample` when the caller grasped already.
        glance: (3,) pose at the grasp (mm, mm, rad) given by the caller (e.g. measured on the
            rig); it takes the place of ``use_glance``.
    """
    goal = np.asarray(goal_mm, dtype=np.float64).reshape(2)
    sample = hand.grasp() if first_sample is None else first_sample
    start = hand.true_pose()
    if glance is not None:
        glance = np.asarray(glance, dtype=np.float64).reshape(3)
    elif use_glance:
        if start is None:
            raise ReachError(f"{type(hand).__name__} has no true pose to glance at: give the "
                             f"pose at the grasp")
        glance = np.asarray(start, dtype=np.float64)
    estimator.reset(glance=glance)
    controller.reset(goal, glance)
    # an estimator that updates elsewhere (`EstimatorProcess`) overlaps the controller's work
    overlapped = callable(getattr(estimator, "submit", None)) and \
        callable(getattr(estimator, "collect", None))
    truth = [] if start is None else [np.asarray(start, float)]
    rows = [np.asarray(sample.features, float)]
    means, covs, actions = [], [], []
    elapsed = 0.0
    n_timed = 0
    t0 = time.perf_counter()
    mean, cov = estimator.step(sample.features, None)
    elapsed += time.perf_counter() - t0
    means.append(mean)
    covs.append(cov)
    end = "budget"
    for _ in range(max_steps):
        if controller.done(mean, cov):
            end = "done"
            break
        t0 = time.perf_counter()
        action = hand.clip_action(controller.act(sample.features, mean, cov))
        elapsed += time.perf_counter() - t0
        try:
            sample = hand.apply(action)
        except EpisodeEnded as exc:
            end = exc.reason if exc.reason in ("drop", "load") else "drop"
            break
        actions.append(action)
        rows.append(np.asarray(sample.features, float))
        if start is not None:
            truth.append(np.asarray(hand.true_pose(), float))
        t0 = time.perf_counter()
        if overlapped:
            # the controller's rollout runs while the estimator process updates
            estimator.submit(sample.features, action)
            controller.prepare(sample.features)
            mean, cov = estimator.collect()
        else:
            mean, cov = estimator.step(sample.features, action)
        elapsed += time.perf_counter() - t0
        n_timed += 1
        means.append(mean)
        covs.append(cov)
    try:
        hand.release()
    except Exception:  # noqa: BLE001 - releasing a dropped object may legitimately fail
        pass
    return ReachOutcome(goal_mm=goal, true_pose=np.array(truth).reshape(-1, 3),
                        mean=np.array(means),
                        cov=np.array(covs), actions=np.array(actions).reshape(-1, 2), end=end,
                        ms_per_step=1000.0 * elapsed / max(n_timed, 1), tolerance_mm=tolerance_mm,
                        features=np.array(rows).reshape(-1, 6))


@dataclass
class GoalSampler:
    """Draws reachable goals from the workspace covered by logged episodes (see module docstring).

    Args:
        displacements: (N, 2) candidate goal displacements (mm).
        visited: (V, 2) visited positions (mm).
        goal_min_mm: shortest goal displacement (> the 4 mm tolerance, so no reach starts solved).
        goal_max_mm: longest displacement (capped by what the data shows, see `from_episodes`).
        coverage_mm: a goal must be this close to visited positions ...
        visited_episode: (V,) episode index of each visited position (``None``: all distinct).
        min_episodes: ... of at least this many different episodes.
    """

    displacements: np.ndarray
    visited: np.ndarray
    goal_min_mm: float = 6.0
    goal_max_mm: float = 15.0
    coverage_mm: float = 1.5
    info: dict = field(default_factory=dict)
    visited_episode: np.ndarray | None = None
    min_episodes: int = 1

    @classmethod
    def from_episodes(cls, episodes: Sequence[Episode], goal_min_mm: float = 6.0,
                      goal_max_mm: float = 15.0, coverage_mm: float = 1.5,
                      trim_end_steps: int = 10, min_episodes: int = 3) -> GoalSampler:
        """Pool displacements and visited positions of ``episodes``.

        The last ``trim_end_steps`` rows of episodes that ended in a drop or overload are left
        out (the object is falling or being squeezed there, not held). ``goal_max_mm`` is lowered
        to the 90th percentile of the displacements the data reached, so goals stay within what
        random actions did from a grasp.
        """
        disp, vis, owner = [], [], []
        for ep in episodes:
            if ep.pose is None:
                continue
            p = np.asarray(ep.pose[:, :2], dtype=np.float64)
            if getattr(ep, "end_reason", None) in ("drop", "load"):
                p = p[:max(len(p) - trim_end_steps, 0)]
            if len(p) < 2 or not np.isfinite(p).all():
                continue
            disp.append(p[1:] - p[0])
            vis.append(p)
            owner.append(np.full(len(p), len(owner)))
        if not disp:
            raise ReachError("no workspace episodes with a true pose to sample goals from")
        d = np.concatenate(disp)
        norms = np.hypot(d[:, 0], d[:, 1])
        p90 = float(np.quantile(norms, 0.9))
        gmax = min(goal_max_mm, max(p90, goal_min_mm + 1.0))
        keep = (norms >= goal_min_mm) & (norms <= gmax)
        if not keep.any():
            raise ReachError(f"workspace episodes never moved {goal_min_mm}–{gmax:.1f} mm from "
                             "their grasp: no reachable goals")
        info = {"episodes": len(disp), "displacement_p90_mm": p90, "goal_min_mm": goal_min_mm,
                "goal_max_mm": gmax, "candidates": int(keep.sum()), "coverage_mm": coverage_mm,
                "min_episodes": int(min_episodes)}
        return cls(displacements=d[keep], visited=np.concatenate(vis), goal_min_mm=goal_min_mm,
                   goal_max_mm=gmax, coverage_mm=coverage_mm, info=info,
                   visited_episode=np.concatenate(owner), min_episodes=int(min_episodes))

    def support(self, goal_mm: np.ndarray) -> int:
        """How many different episodes visited within ``coverage_mm`` of ``goal_mm``."""
        near = np.hypot(*(self.visited - np.asarray(goal_mm, dtype=np.float64)[:2]).T) \
            <= self.coverage_mm
        if self.visited_episode is None:
            return int(near.sum())
        return int(np.unique(self.visited_episode[near]).size)

    def sample(self, start_mm: np.ndarray, rng: np.random.Generator, tries: int = 200
               ) -> np.ndarray:
        """(2,) a goal for a reach starting at true position ``start_mm``."""
        start = np.asarray(start_mm, dtype=np.float64)[:2]
        best, best_key = None, (-1, -np.inf)
        for _ in range(tries):
            g = start + self.displacements[rng.integers(len(self.displacements))]
            n = self.support(g)
            if n >= self.min_episodes:
                return g
            # fallback: the best-supported candidate, then the nearest to the data
            key = (n, -float(np.min(np.hypot(*(self.visited - g).T))))
            if key > best_key:
                best, best_key = g, key
        return best


def load_band_share(features: np.ndarray, low: np.ndarray, high: np.ndarray) -> float:
    """Share of the rows at which an actuator load was at the load band (or beyond it).

    Args:
        features: (T, 6) feature rows (loads in columns 2 and 3).
        low: (2,) the band's lower edge for the two loads (`reach.feature_band`'s load columns).
        high: (2,) the band's upper edge for the two loads.

    Returns:
        The share of rows with a load within `LOAD_BAND_EDGE_FRACTION` of the band's width from
        either edge, or outside the band; 0 for no rows.
    """
    features = np.asarray(features, dtype=np.float64)
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if features.ndim != 2 or features.shape[1] != 6 or low.shape != (2,) or high.shape != (2,):
        raise ValueError(f"load_band_share: features (T, 6) and bands (2,) expected, got "
                         f"{features.shape}, {low.shape}, {high.shape}")
    if not len(features):
        return 0.0
    margin = LOAD_BAND_EDGE_FRACTION * (high - low)
    loads = features[:, 2:4]
    at = (loads <= low + margin) | (loads >= high - margin)
    return float(at.any(axis=1).mean())


def summarize_outcomes(controller: str, outcomes: Sequence[ReachOutcome],
                       load_band: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """The `reach` JSON of a set of reaches (docs/formats.md), plus drops and end reasons.

    Goal error and path length are over ALL reaches (a dropped reach's goal error is its last
    true position before the drop); drops also count as failures in ``success_rate``.
    ``reaches`` holds one record per reach, in goal order (which goals failed, and how).
    ``load_band``: ((2,) low, (2,) high) of the two loads the workspace data held the object
    in; each reach record then says how much of it was spent at the band (`load_band_share`),
    and ``budget_at_load_band`` counts the reaches that ran out of steps with most of their
    steps there (pushing along the band, where the object moves only slowly).
    """
    if not outcomes:
        raise ReachError("no reaches to summarise")
    err = np.array([o.goal_error_mm for o in outcomes])
    path = np.array([o.path_length_mm for o in outcomes])
    ends: dict[str, int] = {}
    for o in outcomes:
        ends[o.end] = ends.get(o.end, 0) + 1
    records = [{"goal_mm": [float(v) for v in o.goal_mm], "end": o.end,
                "steps": len(o.true_pose) - 1, "success": bool(o.success),
                "goal_error_mm": o.goal_error_mm,
                "estimated_goal_error_mm": o.estimated_goal_error_mm,
                "start_error_mm": o.start_error_mm, "path_length_mm": o.path_length_mm}
               for o in outcomes]
    extra: dict = {}
    if load_band is not None:
        shares = [load_band_share(o.features, *load_band) for o in outcomes]
        for record, share in zip(records, shares, strict=True):
            record["load_band_share"] = share
        extra["budget_at_load_band"] = int(sum(o.end == "budget" and share > 0.5
                                               for o, share in zip(outcomes, shares, strict=True)))
    return {
        "controller": controller,
        "goals": len(outcomes),
        "success_rate": float(np.mean([o.success for o in outcomes])),
        "goal_error_mm": {"mean": float(err.mean()), "std": float(err.std())},
        "path_length_mm": {"mean": float(path.mean()), "std": float(path.std())},
        "ms_per_step": float(np.mean([o.ms_per_step for o in outcomes])),
        "drops": int(sum(o.dropped for o in outcomes)),
        "ends": ends,
        "start_error_mm": {"mean": float(np.mean([o.start_error_mm for o in outcomes]))},
        "steps": {"mean": float(np.mean([len(o.true_pose) - 1 for o in outcomes]))},
        **extra,
        "reaches": records,
    }


def run_reaches(make_hand: Callable[[int], Hand], make_controller: Callable[[Hand], Controller],
                estimator, sampler: GoalSampler, goals: int, *, seed: int = 0,
                max_steps: int = 150, use_glance: bool = False, tolerance_mm: float = 4.0,
                progress: Callable[[int], None] | None = None,
                outcomes: list[ReachOutcome] | None = None,
                only: Collection[int] | None = None) -> list[ReachOutcome]:
    """``goals`` reaches, each on a fresh hand from ``make_hand(i)`` (seeded per reach).

    ``outcomes``: a list the finished reaches are appended to as they end (so a caller keeps
    them when a later reach is interrupted); returned. ``only``: run just these goal indices;
    the others are grasped and their goals drawn all the same, so every goal and hand is the
    one of the full run (a run's misses replayed).
    """
    rng = np.random.default_rng(seed)
    outcomes = [] if outcomes is None else outcomes
    for i in range(goals):
        hand = make_hand(i)
        try:
            sample = hand.grasp()
            start = hand.true_pose()
            if start is None:
                raise ReachError(f"{type(hand).__name__} has no true pose")
            goal = sampler.sample(np.asarray(start), rng)
            if only is not None and i not in only:
                continue
            controller = make_controller(hand)
            outcomes.append(run_reach(hand, controller, estimator, goal, max_steps=max_steps,
                                      use_glance=use_glance, tolerance_mm=tolerance_mm,
                                      first_sample=sample))
        finally:
            hand.close()
        if progress is not None:
            progress(i)
    return outcomes
