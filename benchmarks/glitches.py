"""The hardware's three glitches on held-out episodes, through every estimator.

For each estimator and glitch (`hapticpose.estimation.glitches.GLITCHES`, placed at row T/3 of
each episode), prints:
  * the clean and glitched RMSE over the episodes;
  * *excess*: the largest 10-step mean position error above the clean run's in the 30 steps
    after the glitch;
  * *after*: the mean position error 20–60 steps after the glitch minus the clean run's (the
    issue's "back within 20 steps");
  * *recovery*: the largest step after the glitch, within 60, at which the 10-step mean error is
    still above 1.15 × the clean run's + 0.3 mm (0: never);
  * whether every estimate was finite with positive definite covariances and the glitch rows
    gated.

The particle filter's figures average ``--seeds`` seeds per run (its own Monte-Carlo spread is
about 15 % of a single run's error).

Usage::

    python benchmarks/glitches.py --models DIR --data .../rollout_plans/cyl30 [--episodes 8]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from hapticpose.estimation.evaluation import evaluation_episodes  # noqa: E402
from hapticpose.estimation.glitches import GLITCHES, inject  # noqa: E402
from hapticpose.estimation.models import ModelSet  # noqa: E402
from hapticpose.estimation.registry import make_estimator  # noqa: E402

ESTIMATORS = ("observation", "pf", "fixed-lag", "smoother", "ukf")
SMOOTH = np.ones(10) / 10


def _run(estimators, episode):
    """(position error (T,) averaged over ``estimators``, all finite and PD, gated (T,))."""
    errs, ok, gated = [], True, None
    for est in estimators:
        traj = est.estimate(episode)
        ok &= bool(np.isfinite(traj.mean).all() and np.isfinite(traj.cov).all()
                   and np.linalg.eigvalsh(traj.cov).min() > 0)
        errs.append(np.linalg.norm(traj.mean[:, :2] - episode.pose[:, :2], axis=1))
        gated = traj.gated
    return np.mean(errs, axis=0), ok, gated


def main() -> None:
    """Inject each glitch into held-out episodes, run every estimator and print the damage."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--episodes", type=int, default=8, help="held-out episodes, longest first")
    ap.add_argument("--estimators", nargs="+", default=list(ESTIMATORS))
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--seeds", type=int, default=3, help="particle-filter seeds averaged")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    models = ModelSet.load(args.models)
    episodes, _ = evaluation_episodes(models, args.data)
    episodes = sorted((e for e in episodes if len(e) >= 120), key=lambda e: (-len(e), e.name))
    episodes = episodes[:args.episodes]
    print(f"{len(episodes)} held-out episodes ({sum(map(len, episodes))} rows), glitch at T/3")
    print(f"{'estimator':<12}{'glitch':<16}{'clean mm':>9}{'glitched':>9}{'excess':>8}"
          f"{'after':>8}{'recovery':>9}  finite+PD gated")
    for name in args.estimators:
        t0 = time.perf_counter()
        seeds = range(args.seeds) if name == "pf" else (0,)
        ests = [make_estimator(name, models, seed=s,
                               **({"n_particles": args.particles} if name == "pf" else {}))
                for s in seeds]
        clean = [_run(ests, ep)[0] for ep in episodes]
        for kind in GLITCHES:
            se_c = se_g = n = 0.0
            excess, after, recovery, all_ok, all_gated = [], [], 0, True, True
            for ep, e_c in zip(episodes, clean, strict=True):
                at = len(ep) // 3
                g, end = inject(ep, kind, at)
                e_g, ok, gated = _run(ests, g)
                all_ok &= ok
                all_gated &= bool(gated[at:end].all())
                se_c, se_g, n = se_c + np.sum(e_c ** 2), se_g + np.sum(e_g ** 2), n + len(ep)
                m_c, m_g = np.convolve(e_c, SMOOTH, "valid"), np.convolve(e_g, SMOOTH, "valid")
                excess.append(float(np.max(m_g[end:end + 30] - m_c[end:end + 30])))
                after.append(float(np.mean(e_g[end + 20:end + 60] - e_c[end + 20:end + 60])))
                late = np.flatnonzero(m_g[end:end + 60] > 1.15 * m_c[end:end + 60] + 0.3)
                recovery = max(recovery, int(late[-1]) + 1 if late.size else 0)
            print(f"{name:<12}{kind:<16}{np.sqrt(se_c / n):>9.2f}{np.sqrt(se_g / n):>9.2f}"
                  f"{max(excess):>8.2f}{np.mean(after):>+8.2f}{recovery:>9d}  "
                  f"{'yes' if all_ok else 'NO':<9} {'yes' if all_gated else 'NO'}")
        print(f"  ({name}: {time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
