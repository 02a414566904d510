"""The ``hapticpose sim`` commands, through the real entry point."""

from __future__ import annotations

import pytest

pytest.importorskip("mujoco")

from hapticpose.cli import main  # noqa: E402
from hapticpose.data import EpisodeStore, load_episodes  # noqa: E402


def test_sim_collect_writes_a_store_with_true_pose(tmp_path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "sim"
    status = main(["sim", "collect", "--object", "cyl20", "--episodes", "2", "--out", str(out),
                   "--seed", "4", "--max-steps", "60"])
    assert status == 0
    assert "wrote 2 episodes" in capsys.readouterr().out
    assert EpisodeStore.is_store(out)
    eps = load_episodes([out]).episodes  # the same loader every command uses
    assert len(eps) == 2 and all(e.has_pose and e.object == "cyl20" for e in eps)
    assert all(len(e) <= 61 for e in eps)


def test_sim_collect_is_deterministic_across_runs(tmp_path) -> None:  # noqa: ANN001
    for name in ("a", "b"):
        assert main(["sim", "collect", "--object", "cyl30", "--episodes", "1", "--out",
                     str(tmp_path / name), "--seed", "3", "--max-steps", "40"]) == 0
    a, b = (EpisodeStore(tmp_path / n).load()[0] for n in ("a", "b"))
    assert a.content_hash == b.content_hash


def test_sim_collect_rejects_unknown_object_in_one_line(tmp_path, capsys) -> None:  # noqa: ANN001
    status = main(["sim", "collect", "--object", "teapot", "--episodes", "1", "--out",
                   str(tmp_path / "x")])
    assert status == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown sim object 'teapot'" in err[0]
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("flag, value", [("--episodes", "0"), ("--episodes", "-1"),
                                         ("--episodes", "100001"), ("--max-steps", "0"),
                                         ("--max-steps", "1000000")])
def test_sim_collect_out_of_range_counts_are_command_line_errors(tmp_path, capsys, flag,
                                                                 value) -> None:  # noqa: ANN001
    """Exit status 2 like every other out-of-range number (docs/reliability.md); too many
    episodes would make a store whose manifest the loader refuses, too many steps an episode
    over its rows limit."""
    args = {"--episodes": "1", "--max-steps": "10", flag: value}
    assert main(["sim", "collect", "--object", "cyl30", "--out", str(tmp_path / "x"),
                 *[x for kv in args.items() for x in kv]]) == 2
    err = capsys.readouterr().err.strip()
    assert f"argument {flag}" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


def test_sim_objects_lists_the_table(capsys) -> None:  # noqa: ANN001
    assert main(["sim", "objects"]) == 0
    text = capsys.readouterr().out
    for name in ("cyl30", "cyl20", "sqr", "ellipse", "crescent"):
        assert name in text
