"""``hapticpose demo``: the main job end to end on the embedded default."""

from __future__ import annotations

import argparse
from dataclasses import dataclass


@dataclass
class DemoConfig:
    """Options of ``demo``.

    Attributes:
        data: published dataset or store to use instead of simulated data (optional).
        out: where plots and tables are written.
    """

    data: list[str] | None = None
    out: str = "demo_out"


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` command."""
    p = sub.add_parser("demo", help="the main job end to end on an embedded default")
    p.add_argument("--data", nargs="+", metavar="PATH", default=None,
                   help="use this dataset instead of simulated data")
    p.add_argument("--out", default="demo_out", metavar="DIR")
    p.set_defaults(func=lambda a: run_demo(DemoConfig(a.data, a.out)))


def run_demo(cfg: DemoConfig) -> int:
    """Run every stage that is built; say plainly which stages are not."""
    from hapticpose._cli.common import stdout_console
    from hapticpose._cli.data import print_summary_table
    from hapticpose.data import DEFAULT_DATA_DIR, load_episodes, summarize

    out = stdout_console()
    paths = cfg.data or ([str(DEFAULT_DATA_DIR)] if DEFAULT_DATA_DIR.exists() else None)
    if paths is None:
        out.print("demo: no dataset given and the simulator is not built yet; nothing to run.")
        return 3
    out.rule("data")
    print_summary_table(summarize(load_episodes(paths)))
    out.print("demo: training, estimation and reaching are not built yet "
              "(learned models, estimators, simulation, control).")
    return 0
