"""Speed of the MuJoCo hand: control steps/s, physics steps/s, real-time factor, 500-step episode.

Usage: python benchmarks/sim.py [--object NAME] [--steps 500] [--repeats 3] [--collect 10]
       python benchmarks/sim.py --observation SIM_TRAIN SIM_TEST [--real DIR]
       python benchmarks/sim.py --realism N [--real DIR]

The 500-step episode is a grasp followed by 500 control steps of a rolling back-and-forth plan
(re-grasping if the object drops, so exactly 500 steps are timed). Wall and CPU (process) time
are both printed: the machine is shared, and CPU time is the steadier figure. ``--collect``
also times `iter_episodes` (the `sim collect` protocol) on that many episodes.

``--observation`` instead measures how hard the simulated data is: a per-step sklearn MLP from
the six features (set 7) to the pose, trained on one store and scored on another (episode-wise
by construction: different seeds), and the same model on the published cyl30 data with a seeded
episode-wise 75/25 split, so the two figures can be compared.

``--realism N`` prints the behaviour figures the assets README quotes (rolling and squeezing
rates, first-row pose, workspace, end reasons, drop detection, servo lag) for N simulated cyl30
episodes (``sim collect`` protocol, seed 1) beside the same figures of the published cyl30.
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


def _xy_theta(episodes) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    x = np.concatenate([e.features for e in episodes])
    y = np.concatenate([e.pose for e in episodes])
    # θ as (cos, sin) so the regression never sees the wrap.
    return x, np.column_stack([y[:, :2], np.cos(y[:, 2]), np.sin(y[:, 2])])


def observation_rmse(train, test, seed: int = 0) -> dict:  # noqa: ANN001
    """Per-step MLP (features set 7 → pose) trained on ``train``, scored on ``test`` episodes."""
    from sklearn.neural_network import MLPRegressor
    from sklearn.preprocessing import StandardScaler

    xtr, ytr = _xy_theta(train)
    xte, yte = _xy_theta(test)
    sx, sy = StandardScaler().fit(xtr), StandardScaler().fit(ytr)
    mlp = MLPRegressor(hidden_layer_sizes=(64, 64), max_iter=300, early_stopping=True,
                       random_state=seed).fit(sx.transform(xtr), sy.transform(ytr))
    pred = sy.inverse_transform(mlp.predict(sx.transform(xte)))
    err = np.linalg.norm(pred[:, :2] - yte[:, :2], axis=1)
    dth = np.arctan2(pred[:, 3], pred[:, 2]) - np.arctan2(yte[:, 3], yte[:, 2])
    dth = (dth + np.pi) % (2 * np.pi) - np.pi
    base = np.linalg.norm(yte[:, :2] - ytr[:, :2].mean(axis=0), axis=1)
    # How much of the error is a slowly varying per-episode bias (DESIGN §4 measured this on the
    # published data): autocorrelation of the x/y error within episodes, and the RMSE left once
    # each episode's mean error is removed.
    bounds = np.cumsum([0] + [len(e) for e in test])
    exy = pred[:, :2] - yte[:, :2]
    spans = list(zip(bounds[:-1], bounds[1:], strict=True))
    centred = np.concatenate([exy[a:b] - exy[a:b].mean(axis=0) for a, b in spans])

    def autocorr(lag: int) -> float:
        num = den = 0.0
        for a, b in spans:
            e = exy[a:b] - exy.mean(axis=0)
            if b - a > lag:
                num += float((e[lag:] * e[:-lag]).sum())
            den += float((e * e).sum())
        return num / den

    return {"train_rows": len(xtr), "test_rows": len(xte),
            "error_autocorrelation_lag1": autocorr(1), "error_autocorrelation_lag20": autocorr(20),
            "episode_mean_removed_rmse_mm": float(np.sqrt(np.mean(np.sum(centred**2, axis=1)))),
            "position_rmse_mm": float(np.sqrt(np.mean(err**2))),
            "position_rmse_per_axis_mm": float(np.sqrt(np.mean(err**2)) / np.sqrt(2)),
            "orientation_rmse_deg": float(np.degrees(np.sqrt(np.mean(dth**2)))),
            "constant_baseline_rmse_mm": float(np.sqrt(np.mean(base**2)))}


def _print_obs(label: str, r: dict) -> None:
    print(f"  {label}: {r['train_rows']} train / {r['test_rows']} test rows: position RMSE "
          f"{r['position_rmse_mm']:.2f} mm Euclidean ({r['position_rmse_per_axis_mm']:.2f} mm "
          f"per axis), θ RMSE {r['orientation_rmse_deg']:.2f}°; predicting the mean: "
          f"{r['constant_baseline_rmse_mm']:.2f} mm; error autocorrelation lag 1 "
          f"{r['error_autocorrelation_lag1']:.2f}, lag 20 {r['error_autocorrelation_lag20']:.2f}; "
          f"with each episode's mean error removed {r['episode_mean_removed_rmse_mm']:.2f} mm")


def observation_check(train_dir: str, test_dir: str, real_dir: str | None) -> dict:
    """Print and return the observation-model figures on sim data (and on the real cyl30)."""
    from hapticpose.data import DEFAULT_DATA_DIR, load_episodes

    out = {"sim": observation_rmse(load_episodes([train_dir]).episodes,
                                   load_episodes([test_dir]).episodes)}
    print("per-step MLP(64, 64) on features set 7 (q, L, F) → pose:")
    _print_obs("simulated", out["sim"])
    real = real_dir or str(DEFAULT_DATA_DIR / "rollout_plans" / "cyl30")
    from pathlib import Path

    if Path(real).exists():
        eps = load_episodes([real]).episodes
        order = np.random.default_rng(0).permutation(len(eps))
        cut = int(0.75 * len(eps))
        out["real"] = observation_rmse([eps[i] for i in order[:cut]], [eps[i] for i in order[cut:]])
        _print_obs(f"published ({Path(real).name}, episode-wise 75/25)", out["real"])
    return out


def _action_rows(episodes, action) -> np.ndarray:  # noqa: ANN001
    """(N, 5) ``[d|L1|, d|L2|, dx_mm, dθ_rad, setpoint − q1]`` of the rows applying ``action``.

    The last three rows of each episode (a falling object) are left out.
    """
    out = []
    for e in episodes:
        a = np.round(e.action[:-1], 3)
        m = np.all(np.abs(a - np.asarray(action)) < 1e-3, axis=1)
        m[-3:] = False
        dl = np.diff(np.abs(e.features[:, 2:4]), axis=0)
        dx = np.diff(e.pose[:, 0])
        dth = np.diff(np.unwrap(e.pose[:, 2]))
        lag = (e.setpoint[:-1, 0] - e.features[:-1, 0]) if e.setpoint is not None else \
            np.full(len(dx), np.nan)
        out.append(np.column_stack([dl, dx, dth, lag])[m])
    return np.concatenate(out) if out else np.zeros((0, 5))


def realism(episodes) -> dict:  # noqa: ANN001
    """Figures comparing a set of episodes with the published behaviour (same code for both)."""
    lens = np.array([len(e) for e in episodes])
    ends: dict[str, int] = {}
    for e in episodes:
        ends[e.end_reason] = ends.get(e.end_reason, 0) + 1
    pose = np.concatenate([e.pose for e in episodes])
    first = np.array([e.pose[0, :2] for e in episodes])
    q0 = np.array([e.features[0, :2] for e in episodes])
    roll = _action_rows(episodes, (0.01, -0.01))
    squeeze = _action_rows(episodes, (0.01, 0.01))
    drops = [e for e in episodes if e.end_reason == "drop" and len(e) >= 3]
    jump = [float(np.linalg.norm(e.pose[-1, :2] - e.pose[-2, :2])) for e in drops]
    feats = np.concatenate([e.features for e in episodes])
    loads = np.abs(feats[:, 2:4])
    dx = np.concatenate([e.pose[:, 0] - e.pose[0, 0] for e in episodes])
    dth = np.concatenate([np.unwrap(e.pose[:, 2]) - e.pose[0, 2] for e in episodes])
    return {
        "episodes": len(episodes), "rows": int(lens.sum()), "mean_length": float(lens.mean()),
        "ends": ends,
        "x_p1_p99_mm": np.percentile(pose[:, 0], [1, 99]).tolist(),
        "y_p1_p99_mm": np.percentile(pose[:, 1], [1, 99]).tolist(),
        "first_x_mean_std_mm": [float(first[:, 0].mean()), float(first[:, 0].std())],
        "first_y_mean_std_mm": [float(first[:, 1].mean()), float(first[:, 1].std())],
        "first_q_mean": q0.mean(axis=0).tolist(), "first_q_std": q0.std(axis=0).tolist(),
        "roll_dx_mm_per_step": float(roll[:, 2].mean()),
        "roll_dtheta_deg_per_step": float(np.degrees(roll[:, 3].mean())),
        "roll_dload_per_step": [float(roll[:, 0].mean()), float(roll[:, 1].mean())],
        "squeeze_dload_per_step": float(squeeze[:, :2].mean()) if len(squeeze) else float("nan"),
        "servo_lag_median": float(np.nanmedian(roll[:, 4])) if len(roll) else float("nan"),
        "load_p50_p90": np.percentile(loads, [50, 90]).tolist(),
        "force1_p1_p50_p99": np.percentile(feats[:, 4], [1, 50, 99]).tolist(),
        "force2_p1_p50_p99": np.percentile(feats[:, 5], [1, 50, 99]).tolist(),
        "q_p1_p99": np.percentile(feats[:, :2], [1, 99]).tolist(),
        "first_force_mean": np.mean([e.features[0, 4:6] for e in episodes], axis=0).tolist(),
        "first_force_std": np.std([e.features[0, 4:6] for e in episodes], axis=0).tolist(),
        "drop_last_jump_median_mm": float(np.median(jump)) if jump else float("nan"),
        "corr_dx_dtheta": float(np.corrcoef(dx, dth)[0, 1]),
    }


def realism_check(n: int, real_dir: str | None, seed: int = 1) -> dict:
    """Print the `realism` figures of ``n`` simulated cyl30 episodes beside the published cyl30."""
    from pathlib import Path

    from hapticpose.data import DEFAULT_DATA_DIR, load_episodes

    t0 = time.process_time()
    sim = list(iter_episodes(CollectConfig(object_name="cyl30", episodes=n, seed=seed,
                                           progress=False)))
    out = {"sim": realism(sim), "sim_cpu_s": time.process_time() - t0}
    real = Path(real_dir or DEFAULT_DATA_DIR / "rollout_plans" / "cyl30")
    if real.exists():
        out["published"] = realism(load_episodes([real]).episodes)
    keys = list(out["sim"])
    print(f"{'figure':28s} {'simulated cyl30':>34s} {'published cyl30':>34s}")
    for k in keys:
        vals = [out[w][k] if w in out else "" for w in ("sim", "published")]
        fmt = [(f"{v:.4g}" if isinstance(v, float) else
                (" ".join(f"{x:.4g}" for x in v) if isinstance(v, list) else str(v))) for v in vals]
        print(f"{k:28s} {fmt[0]:>34s} {fmt[1]:>34s}")
    return out


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark and print the figures; returns them."""
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="cyl30")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--collect", type=int, default=10,
                    help="episodes for the collection timing (0: skip)")
    ap.add_argument("--observation", nargs=2, metavar=("SIM_TRAIN", "SIM_TEST"), default=None,
                    help="measure the observation model on two simulated stores instead")
    ap.add_argument("--real", default=None,
                    help="published data folder for --observation / --realism")
    ap.add_argument("--realism", type=int, default=0, metavar="N",
                    help="compare N simulated cyl30 episodes with the published cyl30 instead")
    args = ap.parse_args(argv)
    if args.observation:
        return observation_check(*args.observation, args.real)
    if args.realism:
        return realism_check(args.realism, args.real)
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
