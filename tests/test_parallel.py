"""`hapticpose.parallel`: any backend gives the sequential run's output, bit for bit.

A tiny trained model set and synthetic store; a Dask ``LocalCluster`` of two worker processes
stands in for ``dask scheduler`` + ``dask worker --nworkers 2``.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from hapticpose.cli import main
from hapticpose.data import EpisodeStore, read_episode_file
from hapticpose.parallel import (
    ParallelConfig,
    ParallelError,
    TaskError,
    WorkerDiedError,
    run_tasks,
)
from tests.models.synth import synthetic_episodes, train_synthetic_set


# ----------------------------------------------------------------------------- task functions
def _pid(x: int) -> tuple[int, int]:
    return x, os.getpid()


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three is bad")
    return x * x


def _die_on_three(x: int) -> int:
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.2)
    return x


def _torch_threads(_: int) -> int:
    import torch

    return torch.get_num_threads()


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(store dir, models dir) of 10 synthetic episodes and an MLP model set."""
    return train_synthetic_set(tmp_path_factory.mktemp("parallel"),
                               synthetic_episodes(n=10, rows=60, seed=5), seed=1,
                               extra=("--members", "1"))


@pytest.fixture(scope="module")
def cluster():
    """A Dask LocalCluster: 2 worker processes with one thread each (nannies restart them)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=40) as c:
        yield c


def _npz(path) -> dict:  # noqa: ANN001
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _assert_same_arrays(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _backends(cluster) -> list[list[str]]:  # noqa: ANN001
    return [["--jobs", "2"], ["--scheduler", cluster.scheduler_address]]


# ----------------------------------------------------------------------------- the engine
def test_jobs_1_runs_the_plain_loop_in_this_process():
    cfg = ParallelConfig(jobs=1)
    assert cfg.backend == "sequential"
    out = run_tasks(_pid, list(range(4)), [f"ep{i}" for i in range(4)], cfg)
    assert out.values == [(i, os.getpid()) for i in range(4)] and not out.failures
    assert ParallelConfig(jobs=2).backend == "loky"
    assert ParallelConfig(scheduler="tcp://x:1").backend == "dask"


def test_local_jobs_keep_the_order_and_run_elsewhere_on_one_thread():
    cfg = ParallelConfig(jobs=2, progress=False)
    out = run_tasks(_pid, list(range(6)), [f"ep{i}" for i in range(6)], cfg)
    assert [v[0] for v in out.values] == list(range(6))
    assert os.getpid() not in {v[1] for v in out.values}
    assert run_tasks(_torch_threads, [0, 1], ["a", "b"], cfg).values == [1, 1]


def test_bad_options_are_one_line_errors():
    with pytest.raises(ParallelError, match="--jobs"):
        ParallelConfig(jobs=0)
    with pytest.raises(ParallelError, match="between 1 and 1024"):  # not multiprocessing's
        ParallelConfig(jobs=99999999999)                            # OverflowError
    with pytest.raises(ParallelError, match="not both"):
        ParallelConfig(jobs=2, scheduler="tcp://127.0.0.1:1")


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_failing_task_names_its_episode_or_is_skipped(jobs):
    names = [f"ep{i}.npz" for i in range(5)]
    with pytest.raises(TaskError, match=r"^ep3\.npz: ValueError: three is bad$"):
        run_tasks(_fail_on_three, list(range(5)), names, ParallelConfig(jobs=jobs))
    out = run_tasks(_fail_on_three, list(range(5)), names,
                    ParallelConfig(jobs=jobs, skip_bad=True))
    assert out.values == [0, 1, 4, None, 16]
    assert [(f.index, f.name, f.error) for f in out.failures] == [
        (3, "ep3.npz", "ValueError: three is bad")]


def test_a_dead_local_worker_is_one_line_naming_the_episode():
    names = [f"ep{i}.npz" for i in range(8)]
    with pytest.raises(WorkerDiedError) as info:
        run_tasks(_die_on_three, list(range(8)), names, ParallelConfig(jobs=2))
    msg = str(info.value)
    assert "\n" not in msg and "ep3.npz" in msg and "died" in msg
    assert "ep2.npz" not in msg and "ep4.npz" not in msg


_PRESTART_SCRIPT = """
import json, os, sys
from hapticpose.parallel import ParallelConfig, prestart, run_tasks

def probe(module):
    return module in sys.modules, os.getppid()

if __name__ == "__main__":
    cfg = ParallelConfig(jobs=2, progress=False)
    prestart(cfg, ["email.mime.text"])
    out = run_tasks(probe, ["email.mime.text", "email.mime.text"], ["a", "b"], cfg)
    print(json.dumps({"main": os.getpid(), "seen": out.values,
                      "main_has_it": "email.mime.text" in sys.modules}))
"""


def test_prestarted_workers_are_forked_with_the_modules_already_imported(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "prestart_probe.py"
    script.write_text(_PRESTART_SCRIPT)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300, env=env, cwd=os.getcwd())
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert not got["main_has_it"]  # imported in the fork server only, not in this process
    for imported, parent in got["seen"]:
        assert imported and parent != got["main"]  # forked by the server, module ready


def test_missing_paths_are_refused_before_any_task(tmp_path):
    with pytest.raises(ParallelError, match="no such file"):
        run_tasks(_pid, [1], ["a"], ParallelConfig(), paths=[str(tmp_path / "nope")])


def test_cluster_workers_must_see_the_paths(cluster, tmp_path):
    cfg = ParallelConfig(scheduler=cluster.scheduler_address)
    assert run_tasks(_pid, [1, 2], ["a", "b"], cfg, paths=[str(tmp_path)]).values[0][0] == 1
    gone = tmp_path / "only-here"
    gone.mkdir()
    from hapticpose.parallel import check_workers, connect

    client = connect(cluster.scheduler_address)
    try:
        gone.rmdir()  # exists for nobody now: every worker reports it
        with pytest.raises(ParallelError, match="cannot see .*only-here"):
            check_workers(client, [str(gone)])
    finally:
        client.close()


def test_an_unreachable_scheduler_is_one_line(monkeypatch):
    import hapticpose.parallel as parallel

    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT_S", 2.0)
    with pytest.raises(ParallelError, match="cannot reach the Dask scheduler"):
        run_tasks(_pid, [1], ["a"], ParallelConfig(scheduler="tcp://127.0.0.1:9"))


# ----------------------------------------------------------------------------- the commands
def test_estimate_is_identical_for_any_backend(trained, cluster, tmp_path):
    store, models = trained
    base = ["estimate", "--models", str(models), "--data", str(store), "--estimator", "pf",
            "--seed", "3"]
    assert main(base + ["--out", str(tmp_path / "seq.npz")]) == 0
    ref = _npz(tmp_path / "seq.npz")
    for k, extra in enumerate(_backends(cluster)):
        assert main(base + ["--out", str(tmp_path / f"{k}.npz")] + extra) == 0
        _assert_same_arrays(ref, _npz(tmp_path / f"{k}.npz"))
    # per-episode seeds: one episode alone gets the rows it got inside the whole run
    one = EpisodeStore(store).files()[4]
    assert main(["estimate", "--models", str(models), "--data", str(one), "--estimator", "pf",
                 "--seed", "3", "--out", str(tmp_path / "one.npz")]) == 0
    alone = _npz(tmp_path / "one.npz")
    e = list(ref["source"]).index(str(one))
    rows = slice(ref["offsets"][e], ref["offsets"][e + 1])
    np.testing.assert_array_equal(alone["mean"], ref["mean"][rows])


def test_evaluate_is_identical_for_any_backend(trained, cluster, tmp_path):
    store, models = trained
    base = ["evaluate", "--models", str(models), "--data", str(store), "--estimators",
            "observation,pf", "--seed", "1"]

    def results(path) -> dict:  # noqa: ANN001
        res = json.loads(path.read_text())
        for m in res["results"].values():
            del m["ms_per_step"]  # timings excepted
        return res

    assert main(base + ["--json", str(tmp_path / "seq.json")]) == 0
    ref = results(tmp_path / "seq.json")
    for k, extra in enumerate(_backends(cluster)):
        assert main(base + ["--json", str(tmp_path / f"{k}.json")] + extra) == 0
        assert results(tmp_path / f"{k}.json") == ref


def test_smooth_over_a_folder_is_identical_for_any_backend(trained, cluster, tmp_path):
    store, models = trained
    assert main(["smooth", str(store), "--models", str(models), "--out",
                 str(tmp_path / "seq")]) == 0
    files = sorted(p.relative_to(tmp_path / "seq") for p in (tmp_path / "seq").rglob("*.npz"))
    assert len(files) == 10 and all(str(f).endswith(".smoothed.npz") for f in files)
    for k, extra in enumerate(_backends(cluster)):
        assert main(["smooth", str(store), "--models", str(models), "--out",
                     str(tmp_path / str(k))] + extra) == 0
        for f in files:
            _assert_same_arrays(_npz(tmp_path / "seq" / f), _npz(tmp_path / str(k) / f))
    # the single-file form writes the same arrays as the folder form
    one = EpisodeStore(store).files()[0]
    assert main(["smooth", str(one), "--models", str(models), "--out",
                 str(tmp_path / "one.npz")]) == 0
    rel = one.relative_to(store)
    _assert_same_arrays(_npz(tmp_path / "one.npz"),
                        _npz(tmp_path / "seq" / rel.parent / f"{one.name[:-4]}.smoothed.npz"))


def test_smooth_of_several_logs_needs_an_out_dir(trained, capsys):
    store, models = trained
    assert main(["smooth", str(store), "--models", str(models)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out DIR" in err[0]


def test_sim_collect_is_identical_for_any_backend(cluster, tmp_path):
    base = ["sim", "collect", "--object", "cyl30", "--episodes", "3", "--seed", "4",
            "--max-steps", "30"]
    runs = [[]] + _backends(cluster)
    for k, extra in enumerate(runs):
        assert main(base + ["--out", str(tmp_path / str(k))] + extra) == 0
    ref = [read_episode_file(p) for p in EpisodeStore(tmp_path / "0").files()]
    assert len(ref) == 3
    for k in range(1, len(runs)):
        got = [read_episode_file(p) for p in EpisodeStore(tmp_path / str(k)).files()]
        assert [e.name for e in got] == [e.name for e in ref]
        for a, b in zip(ref, got, strict=True):
            for key in ("time", "features", "action", "pose", "setpoint"):
                np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)


def test_a_killed_cluster_worker_has_its_task_rerun(trained, cluster, tmp_path):
    """Kill one worker process while it runs a task: Dask reruns it, the output is complete."""
    from distributed import Client

    from hapticpose.estimation.evaluation import EstimateConfig, estimate

    store, models = trained
    cfg = EstimateConfig(models=str(models), data=[str(store)], estimator="pf", seed=2,
                         out=str(tmp_path / "seq.npz"))
    estimate(cfg)
    killed: list[str] = []
    client = Client(cluster.scheduler_address)

    def kill_one_busy_worker() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            busy = [w for w, keys in client.processing().items() if keys]
            if busy:
                pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(busy[0])
            time.sleep(0.01)

    killer = threading.Thread(target=kill_one_busy_worker)
    killer.start()
    try:
        from dataclasses import replace

        estimate(replace(cfg, out=str(tmp_path / "dask.npz"),
                         parallel=ParallelConfig(scheduler=cluster.scheduler_address)))
    finally:
        killer.join()
        client.wait_for_workers(2, timeout=60)
        client.close()
    assert killed, "no worker was busy to kill"
    _assert_same_arrays(_npz(tmp_path / "seq.npz"), _npz(tmp_path / "dask.npz"))


def test_smooth_stops_on_a_failing_episode_or_skips_it(trained, tmp_path, capsys):
    from dataclasses import replace

    _, models = trained
    eps = synthetic_episodes(n=3, rows=30, seed=9)
    eps[1] = replace(eps[1], pose=None, content_hash="")  # --glance needs a pose
    EpisodeStore(tmp_path / "eps").write(eps)
    bad = EpisodeStore(tmp_path / "eps").files()[1]
    cmd = ["smooth", str(tmp_path / "eps"), "--models", str(models), "--glance"]
    assert main(cmd + ["--out", str(tmp_path / "a")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "true pose" in err[0]
    assert not (tmp_path / "a").exists()
    assert main(cmd + ["--out", str(tmp_path / "b"), "--skip-bad"]) == 1
    err = capsys.readouterr().err
    assert f"skipped {bad}" in err and "smoothed 2 episodes" in err
    assert len(list((tmp_path / "b").rglob("*.smoothed.npz"))) == 2
