r"""Old code against new, interleaved: the speeds the inference seam must keep (within 5 %).

Each round runs one child process per tree — the old tree (``--old-tree``, e.g. a ``git
worktree`` of the commit before the change) and this one — alternating which goes first, and
every child times, on the same model set and episodes (torch on one thread):

* PF step (2,000 particles, the learned models included; ``estimate_online``);
* fixed-lag step (``estimate_online``);
* smoothing a 1,000-step episode;
* batched Γ on a rollout's m × H = 1,000 × 10 windows (``torch_observe``, float32);
* one MPC-cov step (m = 1,000, H = 10, exact Γ, PF update included);
* training: a 3-member LSTM Γ and the MLP transition ensemble, 3 epochs on 40 episodes.

It prints the median of each figure per tree over the rounds and new / old. The machine's speed
drifts by 30–50 % over minutes, so only interleaved rounds on an otherwise idle machine are
comparable; the process CPU time is printed beside the wall time.

Usage::

    git worktree add /tmp/old cb51f67
    python benchmarks/inference_seam.py --old-tree /tmp/old --models /work/models/cyl30_f7_cal \
        --data ../shared/data/haptic_pose_estimation/cyl30 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

FIGURES = ("pf_step_ms", "fixed_lag_step_ms", "smooth_1000_s", "batched_gamma_ms",
           "mpc_cov_step_ms", "fit_gamma_s", "fit_transition_s")


def _timed(fn, repeat: int) -> tuple[float, float]:  # noqa: ANN001
    """Best (wall, process CPU) seconds of ``repeat`` calls after one warm-up."""
    fn()
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu,
                                                                   time.process_time() - c0)
    return best, best_cpu


def child(models_dir: str, data: list[str], steps: int) -> dict[str, list[float]]:
    """The figures of the hapticpose on ``sys.path``: ``{name: [wall, cpu]}`` (module docstring)."""
    import numpy as np
    import torch

    from hapticpose.data import Episode, load_episodes
    from hapticpose.estimation.filters.particle import ParticleFilter
    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.registry import make_estimator

    torch.set_num_threads(1)
    models = ModelSet.load(models_dir)
    eps = sorted((e for e in load_episodes(data, progress=False).episodes
                  if e.pose is not None), key=len, reverse=True)
    ep = eps[0]
    short = Episode(name="short", object=ep.object, time=ep.time[:steps],
                    features=ep.features[:steps], action=ep.action[:steps], pose=ep.pose[:steps])
    out: dict[str, list[float]] = {}
    pf = ParticleFilter.from_models(models, seed=0, n_particles=2000)
    wall, cpu = _timed(lambda: pf.estimate_online(short), 2)
    out["pf_step_ms"] = [1e3 * wall / steps, 1e3 * cpu / steps]
    fl = make_estimator("fixed-lag", models)
    wall, cpu = _timed(lambda: fl.estimate_online(short), 2)
    out["fixed_lag_step_ms"] = [1e3 * wall / steps, 1e3 * cpu / steps]
    parts, t0, total = [], 0.0, 0
    for e in eps:
        take = min(len(e), 1000 - total)
        parts.append((e.time[:take] + t0, e.features[:take], e.action[:take], e.pose[:take]))
        t0, total = parts[-1][0][-1] + 0.11, total + take
        if total >= 1000:
            break
    t, f, a, p = (np.concatenate(x) for x in zip(*parts, strict=True))
    long_ep = Episode(name="long", object=ep.object, time=t, features=f, action=a, pose=p)
    sm = make_estimator("smoother", models)
    out["smooth_1000_s"] = list(_timed(lambda: sm.estimate(long_ep), 2))
    windows = torch.as_tensor(np.lib.stride_tricks.sliding_window_view(
        np.concatenate([ep.features] * (1 + 10000 // len(ep)))[:10000 + models.window - 1],
        models.window, axis=0).transpose(0, 2, 1).copy(), dtype=torch.float32)
    start = {"start": torch.as_tensor(ep.features[:1], dtype=torch.float32).expand(10000, 6)} \
        if models.observation.needs_start else {}
    wall, cpu = _timed(lambda: models.torch_observe(windows, **start), 3)
    out["batched_gamma_ms"] = [1e3 * wall, 1e3 * cpu]
    from hapticpose.control.modelset_rollout import ModelSetRolloutModel
    from hapticpose.control.mpc_cov import CovarianceAwareMPC, MPCCovConfig
    from hapticpose.drivers.base import Hand

    mpc = CovarianceAwareMPC(ModelSetRolloutModel(models), MPCCovConfig(
        samples=1000, horizon=10, gamma_mode="exact", seed=0), Hand.action_low, Hand.action_high)
    est = make_estimator("pf", models, seed=0)
    est.reset(glance=None)
    mean, cov = est.step(ep.features[0], None)
    mpc.reset(ep.pose[0, :2] + np.array([8.0, 4.0]), None)
    walls, cpus = [], []
    for i in range(1, steps):
        t0, c0 = time.perf_counter(), time.process_time()
        mean, cov = est.step(ep.features[i], ep.action[i - 1])
        mpc.act(ep.features[i], mean, cov)
        walls.append(1e3 * (time.perf_counter() - t0))
        cpus.append(1e3 * (time.process_time() - c0))
    out["mpc_cov_step_ms"] = [float(np.median(walls[2:])), float(np.median(cpus[2:]))]
    from hapticpose.data.features import feature_set
    from hapticpose.estimation.observation.lstm import LSTMObservationModel
    from hapticpose.estimation.observation.nets import FitConfig
    from hapticpose.estimation.transition.mlp import MLPTransition

    train, val = eps[:40], eps[40:50]
    for key, make in (
            ("fit_gamma_s", lambda: LSTMObservationModel(
                feature_set(7), 5, fit=FitConfig(epochs=3, lr=3e-3, patience=100), members=3)),
            ("fit_transition_s", lambda: MLPTransition(2, fit=FitConfig(
                epochs=3, batch_size=512, patience=100, max_train_rows=20000)))):
        model = make()
        t0, c0 = time.perf_counter(), time.process_time()
        model.fit(train, seed=0, validation=val)
        out[key] = [time.perf_counter() - t0, time.process_time() - c0]
    return out


def main(argv: list[str] | None = None) -> int:
    """Alternate old / new child rounds and print the medians."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old-tree", required=True, type=Path, help="checkout of the old code")
    p.add_argument("--models", required=True, help="a model set both trees read")
    p.add_argument("--data", nargs="+", required=True, help="labelled episodes (e.g. cyl30)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=60, help="filter / MPC steps per figure")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.models, args.data, args.steps)))
        return 0
    new_tree = Path(__file__).resolve().parent.parent
    trees = {"old": args.old_tree.resolve(), "new": new_tree}
    results: dict[str, list[dict]] = {"old": [], "new": []}
    for r in range(args.rounds):
        for name in (("old", "new") if r % 2 == 0 else ("new", "old")):
            env = dict(os.environ, PYTHONPATH=str(trees[name]), OMP_NUM_THREADS="1")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--old-tree", ".",
                   "--models", args.models, "--steps", str(args.steps), "--data", *args.data]
            proc = subprocess.run(cmd, env=env, cwd=trees[name], capture_output=True, text=True)
            if proc.returncode:
                print(proc.stderr, file=sys.stderr)
                return 1
            results[name].append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(f"round {r + 1}/{args.rounds} {name}: " + ", ".join(
                f"{k} {v[0]:.3g}" for k, v in results[name][-1].items()), file=sys.stderr)

    def median(name: str, key: str, i: int) -> float:
        vals = sorted(res[key][i] for res in results[name])
        n = len(vals)
        return vals[n // 2] if n % 2 else 0.5 * (vals[n // 2 - 1] + vals[n // 2])

    print(f"medians of {args.rounds} interleaved rounds (wall; process CPU in brackets)")
    print(f"{'figure':22s} {'old':>18s} {'new':>18s} {'new/old':>8s} {'(CPU)':>7s}")
    for key in FIGURES:
        o, n = median("old", key, 0), median("new", key, 0)
        oc, nc = median("old", key, 1), median("new", key, 1)
        print(f"{key:22s} {o:9.3f} ({oc:6.3f}) {n:9.3f} ({nc:6.3f}) {n / o:8.3f} "
              f"({nc / oc:5.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
