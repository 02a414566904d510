"""The issue's three glitches on REAL cyl30 episodes, through every estimator.

One row with q1 = 10 (a garbage servo read), three rows of loads at 30000, F1 = 65535 in one row
(an FSR ADC glitch): the estimate must stay finite, PSD and bounded, and be back within 15 % of
the clean run's error within 20 steps of the glitch's end.

Both are slow (about a minute each on a shared 2-core machine; the default suite covers every
estimator with the hypothesis glitch tests of test_gating.py). The first uses a model set trained
in-test on synthetic episodes with the envelope fitted on real cyl30 episodes, so the real rows are
what is gated; the second trains a small set-7 model on real cyl30 episodes (its own envelope,
from `train`).
"""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.data import load_episodes
from hapticpose.estimation.envelope import fit_envelope
from hapticpose.estimation.glitches import GLITCHES, inject
from hapticpose.estimation.registry import make_estimator
from hapticpose.estimation.training import TrainConfig, train
from tests.models.synth import synthetic_episodes

ESTIMATORS = ["observation", "pf", "fixed-lag", "smoother", "ukf"]


def _errors(episode, truth, estimators):
    """(T,) position error of ``episode``'s estimate, averaged over ``estimators``."""
    return np.mean([np.linalg.norm(est.estimate(episode).mean[:, :2] - truth[:, :2], axis=1)
                    for est in estimators], axis=0)


def check_glitch_recovery(models, episodes, estimators=ESTIMATORS, recover_steps=20,
                          n_particles=2000):
    """Finite, PSD, bounded, gated, and back within 15 % of the clean error.

    The particle filter's error curves are averaged over three seeds, and its tolerance adds the
    Monte-Carlo spread measured between two such averages on the clean episode (one run's spread
    is about 15 % by itself).
    """
    k = np.ones(10) / 10
    for name in estimators:
        def build(seed, name=name):
            return make_estimator(name, models, seed=seed,
                                  **({"n_particles": n_particles} if name == "pf" else {}))
        ests = [build(seed) for seed in ((0, 1, 2) if name == "pf" else (0,))]
        for ep in episodes:
            e_clean = _errors(ep, ep.pose, ests)
            spread = np.zeros(len(ep) - 9)
            if name == "pf":
                other = np.convolve(_errors(ep, ep.pose, [build(s) for s in (3, 4, 5)]), k,
                                    "valid")
                spread = np.abs(other - np.convolve(e_clean, k, "valid"))
            for kind in GLITCHES:
                at = len(ep) // 3
                g, end = inject(ep, kind, at)
                errs = []
                for est in ests:
                    traj = est.estimate(g)
                    label = (name, ep.name, kind)
                    assert np.isfinite(traj.mean).all() and np.isfinite(traj.cov).all(), label
                    assert np.linalg.eigvalsh(traj.cov).min() > 0, label
                    assert traj.gated[at:end].all(), label
                    errs.append(np.linalg.norm(traj.mean[:, :2] - ep.pose[:, :2], axis=1))
                    assert errs[-1].max() < 200.0, (label, errs[-1].max())
                err = np.mean(errs, axis=0)
                # 10-step mean errors from `recover_steps` after the glitch on: back within 15 %
                after = slice(end + recover_steps, end + recover_steps + 40)
                e_g = np.convolve(err, k, "valid")[after]
                e_c = np.convolve(e_clean, k, "valid")[after]
                noise = float(spread[after].max())
                assert (e_g <= 1.15 * e_c + 0.3 + noise).all(), (label, float(np.max(e_g - e_c)),
                                                                 noise)


@pytest.fixture(scope="module")
def real_cyl30(real_data_dir):
    eps = load_episodes([str(real_data_dir / "rollout_plans" / "cyl30" / "for_critic")],
                        progress=False).episodes
    eps = sorted((e for e in eps if e.pose is not None and len(e) >= 150), key=lambda e: e.name)
    return eps


@pytest.mark.slow
@pytest.mark.realdata
def test_three_glitches_on_real_episodes_synthetic_models(real_cyl30, tmp_path):
    import torch

    torch.set_num_threads(1)
    models, _ = train(TrainConfig(out="", features=7, observation="mlp", seed=0, epochs=4,
                                  members=1, motion_forms=("odometry",), progress=False),
                      episodes=synthetic_episodes(n=20, rows=50, seed=3))
    models.envelope = fit_envelope(real_cyl30[1:])
    check_glitch_recovery(models, [real_cyl30[0].slice(0, 150)], n_particles=500)


@pytest.mark.slow
@pytest.mark.realdata
def test_three_glitches_on_real_episodes_real_models(real_cyl30):
    import torch

    torch.set_num_threads(1)
    models, _ = train(TrainConfig(out="", features=7, observation="mlp", seed=0, epochs=15,
                                  members=1, motion_forms=("odometry",), progress=False),
                      episodes=real_cyl30[4:])
    check_glitch_recovery(models, real_cyl30[:4])
