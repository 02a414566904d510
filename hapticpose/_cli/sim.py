"""``hapticpose sim collect`` and ``hapticpose sim objects``."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from hapticpose._cli.common import SEED, CliError, int_range, stdout_console
from hapticpose._cli.parallel_args import add_parallel_arguments, parallel_config, start_workers
from hapticpose.data.limits import MAX_ROWS
from hapticpose.parallel import ParallelConfig

#: Most episodes one ``sim collect`` writes: their store's manifest (about 0.5 kB an episode)
#: stays well below the 64 MiB a store manifest may have, so the store can be read back.
MAX_COLLECT_EPISODES = 100_000
#: Most steps an episode may run: its rows (steps + 1) stay within the loader's rows limit.
MAX_COLLECT_STEPS = MAX_ROWS - 1


@dataclass
class SimCollectArgs:
    """Options of ``sim collect`` as parsed (turned into a `CollectConfig`)."""

    object_name: str
    episodes: int
    out: str
    seed: int = 0
    max_steps: int = 800
    parallel: ParallelConfig | None = None


def _collect(a: argparse.Namespace) -> int:
    start_workers(a, ["hapticpose.drivers.sim.collect", "hapticpose.drivers.sim.sim_hand"])
    return sim_collect(SimCollectArgs(a.object_name, a.episodes, a.out, a.seed, a.max_steps,
                                      parallel_config(a)))


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sim`` command group."""
    p = sub.add_parser("sim", help="MuJoCo simulation of the hand")
    ssub = p.add_subparsers(dest="sim_command", required=True, metavar="{collect,objects}")
    c = ssub.add_parser("collect", help="record random-action episodes into an episode store")
    c.add_argument("--object", required=True, dest="object_name", metavar="NAME")
    c.add_argument("--episodes", required=True, type=int_range(1, MAX_COLLECT_EPISODES),
                   metavar="N")
    c.add_argument("--out", required=True, metavar="DIR")
    c.add_argument("--seed", type=SEED, default=0, metavar="S")
    c.add_argument("--max-steps", type=int_range(1, MAX_COLLECT_STEPS), default=800,
                   metavar="T", help="end an episode 'ok' after T steps (default 800)")
    add_parallel_arguments(c)
    c.set_defaults(func=_collect)
    o = ssub.add_parser("objects", help="list the simulated objects")
    o.set_defaults(func=lambda a: sim_objects())


def sim_collect(args: SimCollectArgs) -> int:
    """Run the collection and print a one-line summary."""
    from collections import Counter

    from hapticpose.drivers.sim import CollectConfig, collect, object_spec

    object_spec(args.object_name)  # unknown names fail before any work
    if args.episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {args.episodes}")
    if args.max_steps < 1:
        raise CliError(f"--max-steps must be at least 1, got {args.max_steps}")
    from hapticpose.data import check_output

    check_output(args.out, kind="store")
    reasons: Counter = Counter()
    rows = [0]

    def count(ep) -> None:  # noqa: ANN001
        reasons[ep.end_reason] += 1
        rows[0] += len(ep)

    cfg = CollectConfig(object_name=args.object_name, episodes=args.episodes, out=args.out,
                        seed=args.seed, max_steps=args.max_steps)
    collect(cfg, on_episode=count, parallel=args.parallel)
    ends = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))
    print(f"wrote {args.episodes} episodes, {rows[0]} rows of {args.object_name} to {args.out} "
          f"(ends: {ends})")
    return 0


def sim_objects() -> int:
    """Print the table of simulated objects."""
    from rich.table import Table

    from hapticpose.drivers.sim import OBJECTS

    t = Table(title="simulated objects")
    for col in ("name", "description", "mass g", "friction", "theta"):
        t.add_column(col)
    for s in OBJECTS.values():
        t.add_row(s.name, s.description, f"{s.mass_kg * 1000:.0f}", f"{s.friction:g}",
                  "relative" if s.theta_relative else "absolute")
    stdout_console().print(t)
    return 0
