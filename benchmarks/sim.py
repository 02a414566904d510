"""Speed of the MuJoCo hand: control steps/s, physics steps/s, real-time factor, 500-step episode.

Usage: python benchmarks/sim.py [--object NAME] [--steps 500] [--repeats 3] [--collect 10]

The 500-step episode is a grasp followed by 500 control steps of a rolling back-and-forth plan
(re-grasping if the object drops, so exactly 500 steps are timed). Wall and CPU (process) time
are both printed: the machine is shared, and CPU time is the steadier figure. ``--collect``
also times `iter_episodes` (the `sim collect` protocol) on that many episodes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hapticpose.drivers import EpisodeEnded
from hapticpose.drivers.sim import CollectConfig, iter_episodes
from hapticpose.drivers.sim.sim_hand import SimHand


def _plan(step: int) -> np.ndarray:
    # 30 steps one way, 30 back: the object rolls on the pads without leaving the workspace.
    return np.array([0.01, -0.01]) if (step // 30) % 2 == 0 else np.array([-0.01, 0.01])


def time_episode(object_name: str, steps: int, seed: int) -> dict:
    """Time one grasp and ``steps`` control steps; returns the figures."""
    hand = SimHand(object_name, seed)
    t0, c0 = time.perf_counter(), time.process_time()
    hand.grasp()
    grasp_wall = time.perf_counter() - t0
    regrasps = 0
    t1, c1 = time.perf_counter(), time.process_time()
    for k in range(steps):
        try:
            hand.apply(_plan(k))
        except EpisodeEnded:
            regrasps += 1
            hand.grasp()
    wall = time.perf_counter() - t1
    cpu = time.process_time() - c1
    physics_steps = steps * hand._substeps
    sim_time = steps * hand.config.control_period_s
    hand.close()
    return {"grasp_wall_s": grasp_wall, "steps_wall_s": wall, "steps_cpu_s": cpu,
            "episode_wall_s": time.perf_counter() - t0, "episode_cpu_s": time.process_time() - c0,
            "control_steps_per_s": steps / wall, "physics_steps_per_s": physics_steps / wall,
            "real_time_factor": sim_time / wall, "regrasps": regrasps}


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark and print the figures; returns them."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="cyl30")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--collect", type=int, default=10, help="episodes for the collection timing (0: skip)")
    args = ap.parse_args(argv)
    runs = [time_episode(args.object, args.steps, seed) for seed in range(args.repeats)]
    best = min(runs, key=lambda r: r["episode_wall_s"])
    print(f"object {args.object}, {args.steps}-step episode, best of {args.repeats} "
          f"(control period 0.1 s, {args.steps * 0.1:.0f} s simulated):")
    print(f"  episode wall time          {best['episode_wall_s']:.3f} s "
          f"(grasp {best['grasp_wall_s']:.3f} s + steps {best['steps_wall_s']:.3f} s), "
          f"CPU {best['episode_cpu_s']:.3f} s")
    print(f"  control steps/s            {best['control_steps_per_s']:.0f}")
    print(f"  MuJoCo physics steps/s     {best['physics_steps_per_s']:.0f}")
    print(f"  real-time factor           {best['real_time_factor']:.0f}x")
    print(f"  re-grasps during the run   {best['regrasps']}")
    out = {"episode": best, "runs": runs}
    if args.collect > 0:
        t0, c0 = time.perf_counter(), time.process_time()
        eps = list(iter_episodes(CollectConfig(object_name=args.object, episodes=args.collect,
                                               seed=0, progress=False)))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows = sum(len(e) for e in eps)
        print(f"  sim collect: {args.collect} episodes, {rows} rows in {wall:.2f} s wall "
              f"({cpu:.2f} s CPU): {rows / wall:.0f} rows/s, "
              f"{rows * 0.1 / wall:.0f}x real time (grasps included)")
        out["collect"] = {"episodes": args.collect, "rows": rows, "wall_s": wall, "cpu_s": cpu}
    return out


if __name__ == "__main__":
    main()
