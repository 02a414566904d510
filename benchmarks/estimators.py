"""Estimator benchmarks: speed (1 thread) and the accuracy table on cyl30's held-out test split.

Prints:
  * bare particle filter (3-D random-walk pose, Gaussian measurement, 2,000 particles, bootstrap
    proposal) vs the `particles` library's bootstrap filter on the same data, ms per step;
  * particle-filter step at 2,000 particles with the learned models, online (`step`: one
    ``measure_window`` + ``motion_step`` per sample) and batch-causal (`estimate`);
  * fixed-lag smoother step, online and batch-causal;
  * smoothing a 1,000-step episode (learned-model evaluation included);
  * the accuracy table of `hapticpose evaluate` (observation, ukf, pf, fixed-lag, smoother),
    without and with the glance.

Usage::

    python benchmarks/estimators.py --models /work/models/cyl30_set7_lstm [--skip-accuracy]

The `particles` comparison needs the ``bench`` extra: ``pip install numba && pip install --no-deps
particles`` (particles 0.4 pins numpy<2 but runs on 2.4.6). Times are wall and process CPU:
on a shared machine the CPU figure is the one that means something.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from hapticpose.data import DEFAULT_DATA_DIR, Episode, load_episodes  # noqa: E402
from hapticpose.estimation.filters.particle import (  # noqa: E402
    ParticleFilter,
    ParticleFilterConfig,
    ParticleFilterCore,
)
from hapticpose.estimation.fusion import FusionConfig  # noqa: E402
from hapticpose.factors.error_process import BiasProcess  # noqa: E402

CYL30 = DEFAULT_DATA_DIR / "rollout_plans" / "cyl30"


def _rmse(est: np.ndarray, truth: np.ndarray) -> float:
    """RMSE over all three axes, the third wrapped (our filter treats it as an angle)."""
    err = est - truth
    err[:, 2] = (err[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return float(np.sqrt(np.mean(err ** 2)))


def random_walk_data(T: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """3-D random-walk poses (step σ 0.3) observed with unit Gaussian noise: (T, 3) each."""
    x = np.cumsum(rng.normal(0.0, 0.3, (T, 3)), axis=0)
    return x, x + rng.normal(0.0, 1.0, (T, 3))


def bench_bare(T: int = 300, n: int = 2000) -> dict[str, float]:
    """ms/step of our bare PF core and of `particles`' bootstrap filter on the same data."""
    rng = np.random.default_rng(0)
    truth, y = random_walk_data(T, rng)
    cfg = ParticleFilterConfig(fusion=FusionConfig(bias=BiasProcess(fraction=0.0),
                                                   motion_scale=1.0, measurement_scale=1.0),
                               n_particles=n, student_nu=None, proposal="prior", roughening=0.0)
    core = ParticleFilterCore(cfg, np.random.default_rng(1))
    R, Q, d = np.eye(3), 0.09 * np.eye(3), np.zeros(3)
    core.step(y[0], R, None, None)
    start, cpu = time.perf_counter(), time.process_time()
    ours = np.empty((T, 3))
    for t in range(1, T):
        ours[t] = core.step(y[t], R, d, Q)[0]
    ours_ms = 1e3 * (time.perf_counter() - start) / (T - 1)
    out = {"ours_ms_per_step": ours_ms,
           "ours_cpu_ms_per_step": 1e3 * (time.process_time() - cpu) / (T - 1),
           "ours_rmse": _rmse(ours[1:], truth[1:])}
    try:
        import particles
        from particles import distributions as dists
        from particles import state_space_models as ssm
    except ImportError:
        out["particles_ms_per_step"] = out["particles_cpu_ms_per_step"] = float("nan")
        return out

    class RandomWalk3D(ssm.StateSpaceModel):
        def PX0(self):  # noqa: N802
            return dists.MvNormal(loc=np.zeros(3), cov=np.eye(3))

        def PX(self, t, xp):  # noqa: N802
            return dists.MvNormal(loc=xp, cov=Q)

        def PY(self, t, xp, x):  # noqa: N802
            return dists.MvNormal(loc=x, cov=R)

    fk = ssm.Bootstrap(ssm=RandomWalk3D(), data=list(y))
    alg = particles.SMC(fk=fk, N=n, resampling="systematic", ESSrmin=0.5,
                        collect=[], store_history=False, verbose=False)
    means = []
    start, cpu = time.perf_counter(), time.process_time()
    for _ in alg:
        means.append(np.average(alg.X, weights=alg.W, axis=0))
    theirs_ms = 1e3 * (time.perf_counter() - start) / T
    out["particles_ms_per_step"] = theirs_ms
    out["particles_cpu_ms_per_step"] = 1e3 * (time.process_time() - cpu) / T
    out["particles_rmse"] = _rmse(np.array(means)[1:], truth[1:])
    return out


def _time_filter(est, episode: Episode, online: bool) -> tuple[float, float]:
    """Best of two runs after a warm-up: (wall ms/step, process CPU ms/step).

    CPU time is the figure that survives a shared machine (wall time counts the waits for a
    core); on an idle machine with one thread the two agree.
    """
    run = est.estimate_online if online else est.estimate
    run(episode)  # warm-up
    best, best_cpu = np.inf, np.inf
    for _ in range(2):
        start, cpu = time.perf_counter(), time.process_time()
        run(episode)
        best = min(best, 1e3 * (time.perf_counter() - start) / len(episode))
        best_cpu = min(best_cpu, 1e3 * (time.process_time() - cpu) / len(episode))
    return best, best_cpu


def concatenated(episodes: list[Episode], rows: int) -> Episode:
    """One ``rows``-step episode made of consecutive real episodes (time kept increasing)."""
    parts, t0, total = [], 0.0, 0
    for ep in episodes:
        take = min(len(ep), rows - total)
        parts.append((ep.time[:take] + t0, ep.features[:take], ep.action[:take], ep.pose[:take]))
        t0 = parts[-1][0][-1] + 0.11
        total += take
        if total >= rows:
            break
    time_s, feats, act, pose = (np.concatenate(x) for x in zip(*parts, strict=True))
    return Episode(name=f"concat{rows}", object="cyl30", time=time_s, features=feats,
                   action=act, pose=pose)


def bench_models(models_dir: str) -> dict[str, tuple[float, float]]:
    """Per-step times of the estimators with the learned models (torch on one thread).

    Every entry but ``episode_rows`` is ``(wall, process CPU)``.
    """
    import torch

    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.registry import make_estimator

    torch.set_num_threads(1)
    models = ModelSet.load(models_dir)
    eps = [e for e in load_episodes([str(CYL30)], progress=False).episodes if e.pose is not None]
    eps.sort(key=len, reverse=True)
    long_ep = concatenated(eps, 1000)
    ep = eps[0]
    out: dict[str, Any] = {"episode_rows": float(len(ep))}
    pf = ParticleFilter.from_models(models, seed=0, n_particles=2000)
    out["pf_online_ms_per_step"] = _time_filter(pf, ep, online=True)
    out["pf_batch_ms_per_step"] = _time_filter(pf, ep, online=False)
    fl = make_estimator("fixed-lag", models)
    out["fixed_lag_online_ms_per_step"] = _time_filter(fl, ep, online=True)
    out["fixed_lag_batch_ms_per_step"] = _time_filter(fl, ep, online=False)
    ukf = make_estimator("ukf", models)
    out["ukf_online_ms_per_step"] = _time_filter(ukf, ep, online=True)
    # Model evaluation alone, per step (what the online filters pay on top of their core).
    w = np.repeat(ep.features[:1], models.window, axis=0)
    start, cpu = time.perf_counter(), time.process_time()
    for t in range(1, 201):
        models.measure_window(w, None, start=ep.features[0])
        models.motion_step(w, ep.features[t], ep.action[t - 1])
    out["models_online_ms_per_step"] = (1e3 * (time.perf_counter() - start) / 200,
                                        1e3 * (time.process_time() - cpu) / 200)
    sm = make_estimator("smoother", models)
    sm.estimate(long_ep)
    best, best_cpu = np.inf, np.inf
    for _ in range(3):
        start, cpu = time.perf_counter(), time.process_time()
        sm.estimate(long_ep)
        best = min(best, time.perf_counter() - start)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    out["smooth_1000_steps_s"] = (best, best_cpu)
    return out


def accuracy(models_dir: str) -> dict[str, dict]:
    """The `hapticpose evaluate` table, without and with the glance."""
    from hapticpose.estimation.evaluation import EvaluateConfig, evaluate

    names = ["observation", "ukf", "pf", "fixed-lag", "smoother"]
    return {g: evaluate(EvaluateConfig(models=models_dir, data=[str(CYL30)], estimators=names,
                                       glance=(g == "glance"), progress=False))
            for g in ("no glance", "glance")}


def main(argv: list[str] | None = None) -> None:
    """Run and print every benchmark."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", required=True, help="a trained model set directory")
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--skip-models", action="store_true")
    a = p.parse_args(argv)
    bare = bench_bare()
    print("bare PF, 3-D random walk, 2,000 particles, bootstrap proposal (wall / CPU ms per step)")
    print(f"  ours       {bare['ours_ms_per_step']:.3f} / {bare['ours_cpu_ms_per_step']:.3f}"
          f"   (RMSE {bare['ours_rmse']:.3f})")
    if np.isfinite(bare["particles_ms_per_step"]):
        print(f"  particles  {bare['particles_ms_per_step']:.3f} / "
              f"{bare['particles_cpu_ms_per_step']:.3f}   (RMSE {bare['particles_rmse']:.3f})")
        print(f"  ratio ours/particles = "
              f"{bare['ours_ms_per_step'] / bare['particles_ms_per_step']:.2f} wall, "
              f"{bare['ours_cpu_ms_per_step'] / bare['particles_cpu_ms_per_step']:.2f} CPU "
              f"(target <= 0.5)")
    else:
        print("  particles  not installed (pip install --no-deps particles; see pyproject)")
    if not a.skip_models:
        m = bench_models(a.models)

        def f(key: str) -> str:
            return f"{m[key][0]:.3f} / {m[key][1]:.3f}"

        print(f"learned models ({a.models}), torch 1 thread, episode of "
              f"{int(m['episode_rows'])} rows; wall / CPU")
        print(f"  model evaluation alone (measure_window + motion_step): "
              f"{f('models_online_ms_per_step')} ms/step")
        print(f"  PF 2,000 particles: online step {f('pf_online_ms_per_step')} ms (target <= 1.5),"
              f" batch-causal {f('pf_batch_ms_per_step')} ms/step")
        print(f"  fixed-lag: online step {f('fixed_lag_online_ms_per_step')} ms (target <= 1.5), "
              f"batch-causal {f('fixed_lag_batch_ms_per_step')} ms/step")
        print(f"  UKF: online step {f('ukf_online_ms_per_step')} ms")
        print(f"  smoothing a 1,000-step episode: {f('smooth_1000_steps_s')} s (target <= 0.3)")
    if not a.skip_accuracy:
        for label, res in accuracy(a.models).items():
            print(f"accuracy, cyl30 test split, {label}: {res['episodes']} episodes, "
                  f"{res['rows']} rows ({res['excluded']} excluded as training data)")
            print(f"  {'estimator':<12}{'pos mm':>8}{'axis mm':>9}{'θ °':>7}{'NEES':>7}"
                  f"{'cov95':>7}{'ms/step':>9}")
            for name, r in res["results"].items():
                print(f"  {name:<12}{r['position_rmse_mm']:>8.2f}"
                      f"{r['position_rmse_per_axis_mm']:>9.2f}{r['orientation_rmse_deg']:>7.2f}"
                      f"{r['nees']:>7.2f}{r['coverage95']:>7.3f}{r['ms_per_step']:>9.3f}")


if __name__ == "__main__":
    main()
