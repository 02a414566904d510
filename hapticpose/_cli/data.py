"""``hapticpose data info`` and ``hapticpose data convert``."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from hapticpose._cli.common import (
    SKIP_BAD_HELP,
    CliError,
    print_skipped,
    stderr_console,
    stdout_console,
    write_json,
)


@dataclass
class DataInfoConfig:
    """Options of ``data info``."""

    paths: list[str] = field(default_factory=list)
    json: bool = False
    strict: bool = False
    skip_bad: bool = False


@dataclass
class DataConvertConfig:
    """Options of ``data convert``."""

    paths: list[str] = field(default_factory=list)
    out: str = ""
    strict: bool = False
    skip_bad: bool = False
    topics: str | None = None


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``data`` command group."""
    p = sub.add_parser("data", help="inspect and convert episode data")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="{info,convert}")
    info = dsub.add_parser("info", help="summarise episodes below PATH(s)")
    info.add_argument("paths", nargs="+", metavar="PATH")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.add_argument("--strict", action="store_true", help=argparse.SUPPRESS)  # the default now
    info.add_argument("--skip-bad", action="store_true", help=SKIP_BAD_HELP)
    info.set_defaults(func=lambda a: data_info(DataInfoConfig(a.paths, a.json, a.strict,
                                                              a.skip_bad)))
    conv = dsub.add_parser("convert", help="published pickles, MCAP files or ROS 2 bags → the "
                                           "project's own store")
    conv.add_argument("paths", nargs="+", metavar="PATH")
    conv.add_argument("--out", required=True, metavar="DIR")
    conv.add_argument("--strict", action="store_true", help=argparse.SUPPRESS)  # the default now
    conv.add_argument("--skip-bad", action="store_true", help=SKIP_BAD_HELP)
    conv.add_argument("--topics", default=None, metavar="MAP.json",
                      help="which MCAP / ROS 2 bag topics hold the episode (docs/interop.md)")
    conv.set_defaults(func=lambda a: data_convert(DataConvertConfig(
        a.paths, a.out, a.strict, skip_bad=a.skip_bad, topics=a.topics)))


def data_info(cfg: DataInfoConfig) -> int:
    """Summarise the episodes below ``cfg.paths`` (a bad file is an error unless skipped)."""
    from hapticpose.data import load_episodes, summarize

    result = load_episodes(cfg.paths, skip_bad=cfg.skip_bad and not cfg.strict, progress=None)
    summary = summarize(result)
    print_skipped(result.errors)
    if cfg.json:
        write_json(summary, None)
    else:
        print_summary_table(summary)
    return 0


def print_summary_table(summary: dict) -> None:
    """Print a data summary (from `hapticpose.data.summarize`) as a table."""
    from rich.table import Table

    t = Table(title=f"{summary['episodes']} episodes, {summary['rows']} rows "
                    f"({summary['files']} files, {summary['duplicates_skipped']} duplicates "
                    f"skipped, {summary['bad_files']} bad)")
    for col in ("object", "files", "duplicates", "episodes", "rows", "plans", "end reasons"):
        t.add_column(col, justify="left" if col in ("object", "end reasons") else "right")
    for obj, s in summary["objects"].items():
        reasons = ", ".join(f"{k} {v}" for k, v in s["end_reasons"].items())
        t.add_row(obj, str(s["files"]), str(s["duplicates_skipped"]), str(s["episodes"]),
                  str(s["rows"]), str(s["plans"]), reasons)
    out = stdout_console()
    out.print(t)
    for sess in summary["sessions"]:
        out.print(f"session {sess['settings']}: {sess['episodes']} episodes", highlight=False)


def data_convert(cfg: DataConvertConfig) -> int:
    """Convert all episodes below ``cfg.paths`` into an episode store at ``cfg.out``."""
    from hapticpose.data import EpisodeStore, check_output

    out = check_output(cfg.out, kind="store", inputs=cfg.paths)
    result = _load_for_convert(cfg)
    err = stderr_console()
    print_skipped(result.errors)
    store = EpisodeStore(out)
    from rich.progress import Progress

    with Progress(console=err, transient=True) as prog:
        task = prog.add_task("writing episodes", total=len(result.episodes))
        store.write(result.episodes, on_written=lambda _ep: prog.advance(task))
    err.print(f"wrote {len(result.episodes)} episodes to {out} "
              f"({result.duplicates_skipped} duplicates skipped, {len(result.errors)} bad files "
              "skipped)", highlight=False)
    return 0


def _load_for_convert(cfg: DataConvertConfig):  # noqa: ANN202
    """Episodes of ``cfg.paths``.

    MCAP files / ROS 2 bags through the topic map, the rest as published pickles or store
    episodes.
    """
    from hapticpose.data import load_episodes
    from hapticpose.data.mcap_bag import TopicMap, is_mcap_path, load_bag_episodes

    bags = [p for p in cfg.paths if is_mcap_path(p)]
    rest = [p for p in cfg.paths if p not in bags]
    if cfg.topics and not bags:
        raise CliError("--topics applies to MCAP files or ROS 2 bags; none was given")
    result = (load_episodes(rest, skip_bad=cfg.skip_bad and not cfg.strict, progress=None)
              if rest else None)
    if bags:
        topics = TopicMap.from_json(cfg.topics) if cfg.topics else None
        from_bags = load_bag_episodes(bags, topics, strict=cfg.strict or not cfg.skip_bad)
        if result is None:
            return from_bags
        result.merge(from_bags)
    return result
