"""Random-action data collection in the simulator, following the paper's protocol.

Grasp (close to the closing load), apply a random sequence of held action primitives until the
object drops or a servo overloads, re-grasp, repeat. Each episode is written to an
`EpisodeStore` as soon as it ends (so a crash loses at most the episode in flight), with the
true pose.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.data.store import EpisodeStore
from hapticpose.drivers.base import EpisodeEnded
from hapticpose.parallel import ParallelConfig, imap

if TYPE_CHECKING:
    from hapticpose.drivers.sim.sim_hand import SimConfig

#: Action primitives (normalised set-point increments per step, before scaling) and their
#: weights: the most frequent actions of the published cyl30 plans, with their counts.
ACTION_PRIMITIVES: tuple[tuple[tuple[float, float], float], ...] = (
    ((0.01, -0.01), 16957), ((-0.01, 0.01), 12579), ((0.01, 0.01), 2874),
    ((0.015, 0.0), 1045), ((0.005, 0.005), 1032), ((0.0, 0.015), 984),
    ((-0.015, 0.0), 685), ((0.0, -0.015), 660), ((-0.005, 0.005), 490),
    ((0.005, -0.005), 436), ((0.01, 0.0), 368), ((-0.01, -0.01), 245), ((0.0, 0.01), 236),
)


@dataclass(frozen=True)
class CollectConfig:
    """Options of `collect`.

    Attributes:
        object_name: sim object (see `hapticpose.drivers.sim.objects.OBJECTS`).
        episodes: number of episodes to record.
        out: the store directory.
        seed: seeds the hand and the action plans (same seed → identical store content).
        max_steps: an episode that neither drops nor overloads ends ``ok`` after this many steps.
        hold_steps: (lo, hi) range of steps a primitive is held, drawn log-uniformly (the
            published plans hold an action for 4 / 18 / 84 steps at the 10/50/90th percentile).
        jitter: std of the per-step action noise (the published plans have about 3e-4).
        jitter_probability: fraction of held segments that carry the jitter.
        progress: show a progress bar on stderr.
        sim_config: hand parameters (`SimConfig()` when ``None``).
    """

    object_name: str = "cyl30"
    episodes: int = 10
    out: str = ""
    seed: int = 0
    max_steps: int = 800
    hold_steps: tuple[int, int] = (4, 120)
    jitter: float = 3e-4
    jitter_probability: float = 0.3
    progress: bool = True
    sim_config: SimConfig | None = field(default=None, compare=False)


def random_actions(rng: np.random.Generator, cfg: CollectConfig) -> Iterator[np.ndarray]:
    """An endless stream of (2,) actions: primitives held for a random number of steps.

    Args:
        rng: the plan's randomness.
        cfg: hold range and jitter.

    Yields:
        (2,) action, normalised units, within the published bounds.
    """
    prims = np.array([p for p, _ in ACTION_PRIMITIVES])
    weights = np.array([w for _, w in ACTION_PRIMITIVES], dtype=np.float64)
    weights /= weights.sum()
    while True:
        base = prims[rng.choice(len(prims), p=weights)]
        hold = int(np.exp(rng.uniform(np.log(cfg.hold_steps[0]), np.log(cfg.hold_steps[1] + 1))))
        noisy = rng.random() < cfg.jitter_probability
        for _ in range(hold):
            a = base + (rng.normal(0.0, cfg.jitter, 2) if noisy else 0.0)
            yield np.clip(a, -0.015, 0.02)


def run_episode(hand, rng: np.random.Generator, cfg: CollectConfig, name: str) -> Episode:  # noqa: ANN001
    """Grasp with ``hand`` (a `SimHand`), run random actions to the end, return the episode.

    Row t holds the sample and pose before the action of row t; the final row (the sample at the
    drop/overload) has a zero action.
    """
    sample = hand.grasp()
    times, feats, poses, actions = [sample.time], [sample.features], [hand.true_pose()], []
    setpoints = [hand.setpoint]
    reason = "ok"
    plan = random_actions(rng, cfg)
    for _ in range(cfg.max_steps):
        a = hand.clip_action(next(plan))
        actions.append(a)
        try:
            sample = hand.apply(a)
        except EpisodeEnded as end:
            reason = end.reason
            sample = hand.read()
        times.append(sample.time)
        feats.append(sample.features)
        poses.append(hand.true_pose())
        setpoints.append(hand.setpoint)
        if reason != "ok":
            break
    if reason == "ok":
        hand.release()
    actions.append(np.zeros(2))
    hc = hand.config
    return Episode(
        name=name, object=hand.object_name, time=np.array(times), features=np.array(feats),
        action=np.array(actions), pose=np.array(poses), end_reason=reason,
        settings={"motor_offset_1": float(hc.q_offset[0]), "motor_offset_2": float(hc.q_offset[1]),
                  "closing_load": float(hc.closing_load_units)},
        source="", plan=name, setpoint=np.array(setpoints),
    )


def episode_seeds(seed: int, index: int) -> tuple[int, np.random.Generator]:
    """The hand seed and plan generator of episode ``index`` of a run seeded ``seed``.

    Spawned from ``SeedSequence([seed, index])``: an episode is the same whichever worker
    simulates it and however many episodes come before it.
    """
    hand_seed, plan_seed = np.random.SeedSequence([int(seed), int(index)]).spawn(2)
    return int(hand_seed.generate_state(1)[0]), np.random.default_rng(plan_seed)


@dataclass(frozen=True)
class EpisodeJob:
    """Episode ``index`` of a collection run, as sent to a worker."""

    cfg: CollectConfig
    index: int


def episode_name(cfg: CollectConfig, index: int) -> str:
    """The name of episode ``index`` (``sim/<object>/seed<S>/ep<index>``)."""
    return f"sim/{cfg.object_name}/seed{cfg.seed}/ep{index:04d}"


def simulate_episode(job: EpisodeJob) -> Episode:
    """Simulate one episode on a fresh hand with the episode's own seeds."""
    from hapticpose.drivers.sim.sim_hand import SimHand

    hand_seed, plan_rng = episode_seeds(job.cfg.seed, job.index)
    hand = SimHand(job.cfg.object_name, hand_seed, job.cfg.sim_config)
    try:
        return run_episode(hand, plan_rng, job.cfg, episode_name(job.cfg, job.index))
    finally:
        hand.close()


def iter_episodes(cfg: CollectConfig, parallel: ParallelConfig | None = None
                  ) -> Iterator[Episode]:
    """Simulated episodes of ``cfg`` in index order, each seeded by (seed, index).

    Args:
        cfg: the collection.
        parallel: where the episodes are simulated (default: this process, no progress bar);
            the episodes are the same for any choice.
    """
    parallel = parallel or ParallelConfig(progress=False)
    jobs = [EpisodeJob(cfg, i) for i in range(cfg.episodes)]
    names = [episode_name(cfg, i) for i in range(cfg.episodes)]
    for _, ep in imap(simulate_episode, jobs, names, parallel,
                      label=f"sim collect {cfg.object_name}"):
        yield ep


def collect(cfg: CollectConfig, on_episode: Callable[[Episode], None] | None = None,
            parallel: ParallelConfig | None = None) -> list[Path]:
    """Record ``cfg.episodes`` episodes into the store at ``cfg.out``, in index order.

    Args:
        cfg: the collection (``cfg.progress`` shows one bar across all workers).
        on_episode: called with each episode once written.
        parallel: ``--jobs`` / ``--scheduler`` (default: this process).

    Returns:
        Paths of the episode files written.
    """
    from dataclasses import replace

    parallel = replace(parallel or ParallelConfig(), progress=cfg.progress)
    store = EpisodeStore(Path(cfg.out))
    return store.write(iter_episodes(cfg, parallel), manifest_every=1, on_written=on_episode)
