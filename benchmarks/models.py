"""Speed and motion-prior figures of the learned models on cyl30 (printed, not asserted).

* full training time (observation + critic + transition + motion prior) through `train()`;
* LSTM Γ at batch 1 (ms/step, 1 torch thread) and batched (steps/s, 2 threads);
* `ModelSet.measure_window` (Γ + critic) at batch 1;
* local GP ms/query (batch 1 and batched);
* motion prior on the TEST role: 1/10/50/100-step integrated error of both forms vs zero motion;
* transition model one-step error in feature space vs the zero-change baseline (the set's own
  backend, and with ``--transitions lstm,gp`` those backends fitted on the same train role).

    nice python benchmarks/models.py --seed 0 --out /work/models/bench_cyl30_s0
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def _first_member(net):  # noqa: ANN001, ANN202
    """A one-member `WindowEnsemble` holding member 0 of ``net`` (eval mode)."""
    from hapticpose.estimation.observation.nets import WindowEnsemble

    one = WindowEnsemble(net.config, 1, net.input.columns.tolist(), net.window,
                         net.input.mean.numpy(), net.input.scale.numpy(), net.out_dim,
                         net.extra.mean.numpy() if net.extra_dim else None,
                         net.extra.scale.numpy() if net.extra_dim else None)
    params = dict(net.named_parameters())
    one.load_state_dict({k: params[k][:1] if k in params else v
                         for k, v in net.state_dict().items()})
    return one.eval()

def _time_per_call(fn, n: int) -> float:  # noqa: ANN001
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def _median_time(fn, n: int) -> float:  # noqa: ANN001
    """Median seconds per call over ``n`` calls after one warm-up (the box's speed varies)."""
    fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    """Run every measurement and print it."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/hapticpose_bench_models")
    ap.add_argument("--observation", default="lstm")
    ap.add_argument("--threads", type=int, default=2, help="torch threads for training")
    ap.add_argument("--json", default=None)
    ap.add_argument("--transitions", default="",
                    help="also fit these transition backends (e.g. lstm,gp) and compare")
    ap.add_argument("--models", default=None,
                    help="measure an already trained set-7 model set instead of training one")
    args = ap.parse_args()

    from hapticpose.data import DEFAULT_DATA_DIR, SplitConfig, feature_set, split_episodes
    from hapticpose.estimation.motion import GammaDifferenceMotion, motion_errors
    from hapticpose.estimation.observation import LocalGPObservationModel
    from hapticpose.estimation.observation.windows import episode_starts, episode_windows
    from hapticpose.estimation.training import TrainConfig, load_training_episodes, train
    from hapticpose.estimation.transition import BACKENDS as TRANSITION_BACKENDS
    from hapticpose.estimation.transition import transition_samples

    report: dict = {"loadavg_start": __import__("os").getloadavg()}
    print(f"machine load average at start (1/5/15 min): {report['loadavg_start']} on "
          f"{__import__('os').cpu_count()} CPUs — timings under contention are upper bounds")
    data = str(DEFAULT_DATA_DIR / "rollout_plans" / "cyl30")
    eps = load_training_episodes([data], None)
    torch.set_num_threads(args.threads)
    if args.models:
        from hapticpose.estimation.models import ModelSet

        models = ModelSet.load(args.models)
        rep = models.manifest["training"]
        if rep["config"]["seed"] != args.seed:
            raise SystemExit(f"{args.models} was trained with seed {rep['config']['seed']}; "
                             f"pass --seed {rep['config']['seed']}")
        report["training_timings_s"] = rep["timings"]
        print(f"(training not re-run) {args.models}: its manifest's train() timings: "
              f"{', '.join(f'{k} {v:.1f}' for k, v in rep['timings'].items())} s")
    else:
        t0 = time.perf_counter()
        c0 = time.process_time()
        models, rep = train(TrainConfig(data=[data], out=args.out, features=7,
                                        observation=args.observation, seed=args.seed,
                                        threads=args.threads, progress=False), episodes=eps)
        report["training_wall_s"] = time.perf_counter() - t0
        report["training_cpu_s"] = time.process_time() - c0
        report["training_timings_s"] = rep["timings"]
        print(f"full training (Γ {args.observation} + critic + transition + motion), cyl30 set 7,"
              f" {args.threads} threads: {report['training_wall_s']:.1f} s wall, "
              f"{report['training_cpu_s']:.1f} s CPU "
              f"({', '.join(f'{k} {v:.1f}' for k, v in rep['timings'].items())})")

    roles = split_episodes(eps, SplitConfig(by="episode", seed=args.seed))
    test = roles["test"]
    wins = episode_windows(test, models.window)
    starts = episode_starts(test)
    row0 = test[0].features[0]
    needs_start = getattr(models.observation, "needs_start", False)

    def start_of(rows: np.ndarray) -> dict:
        return {"start": torch.as_tensor(rows, dtype=torch.float32)} if needs_start else {}

    torch.set_num_threads(1)
    one = torch.as_tensor(wins[:1])
    s1 = start_of(starts[:1])
    report["lstm_batch1_ms"] = 1e3 * _time_per_call(lambda: models.torch_observe(one, **s1),
                                                    500)
    report["measure_window_ms"] = 1e3 * _time_per_call(
        lambda: models.measure_window(wins[7], start=row0), 300)
    report["motion_step_ms"] = 1e3 * _time_per_call(
        lambda: models.motion_step(wins[7], test[0].features[8], test[0].action[7]), 300)
    torch.set_num_threads(2)
    reps = max(1, 100000 // len(wins) + 1)
    big = torch.as_tensor(np.concatenate([wins] * reps)[:100000])
    big_start = np.concatenate([starts] * reps)[:100000]
    sb = start_of(big_start)
    dt = _median_time(lambda: models.torch_observe(big, **sb), 5)
    report["lstm_batched_steps_per_s"] = big.shape[0] / dt
    print(f"LSTM Γ batch 1 (1 thread): {report['lstm_batch1_ms']:.3f} ms/step; "
          f"measure_window (Γ + critic): {report['measure_window_ms']:.3f} ms; "
          f"motion_step: {report['motion_step_ms']:.3f} ms; batched 100k windows (2 threads, "
          f"float32, median of 5): {report['lstm_batched_steps_per_s']:.0f} steps/s")
    obs = models.observation
    if hasattr(obs, "predict_windows") and hasattr(obs, "coder"):
        from hapticpose.estimation.inference import run_batched, to_inference

        ens = obs._ensemble() if hasattr(obs, "_ensemble") else obs.net
        rel = obs._relative(big.numpy(), big_start) if needs_start else big.numpy()
        dt = _median_time(lambda: run_batched(ens, rel, precision="bfloat16"), 5)
        report["lstm_batched_bf16_steps_per_s"] = big.shape[0] / dt
        # what bf16 costs in accuracy: the same test windows both ways, decoded to mm
        n = len(wins)
        f32 = obs.coder.decode(run_batched(ens, rel[:n]))
        b16 = obs.coder.decode(run_batched(ens, rel[:n], precision="bfloat16"))
        diff = np.hypot(*(f32[:, :2] - b16[:, :2]).T)
        report["bf16_vs_float32_mm"] = {"rms": float(np.sqrt(np.mean(diff ** 2))),
                                        "max": float(diff.max())}
        print(f"  bf16 path (run_batched(..., precision='bfloat16'), 2 threads, median of 5): "
              f"{report['lstm_batched_bf16_steps_per_s']:.0f} steps/s; on the {n} test windows "
              f"it moves Γ by {report['bf16_vs_float32_mm']['rms']:.3f} mm RMS, "
              f"{report['bf16_vs_float32_mm']['max']:.3f} mm max")
    net = ens if hasattr(obs, "coder") else getattr(obs, "net", None)
    if net is not None and int(getattr(net, "members", 1)) > 1:
        single = to_inference(_first_member(net))
        one_rel = torch.as_tensor(rel[:1], dtype=torch.float32)
        big_rel = torch.as_tensor(rel, dtype=torch.float32)
        torch.set_num_threads(1)
        with torch.no_grad():
            report["lstm_1member_batch1_ms"] = 1e3 * _time_per_call(
                lambda: single(one_rel), 500)
            torch.set_num_threads(2)
            dt = _median_time(lambda: single(big_rel), 5)
        report["lstm_1member_batched_steps_per_s"] = big.shape[0] / dt
        print(f"  the same Γ with 1 of its {net.members} members (network only, float32): "
              f"{report['lstm_1member_batch1_ms']:.3f} ms/step at batch 1, "
              f"{report['lstm_1member_batched_steps_per_s']:.0f} steps/s batched")

    torch.set_num_threads(1)
    gp = LocalGPObservationModel(feature_set(7), models.window)
    t0 = time.perf_counter()
    gp.fit(roles["train"], seed=args.seed)
    report["gp_fit_s"] = time.perf_counter() - t0
    report["gp_batch1_ms_per_query"] = 1e3 * _time_per_call(
        lambda: gp.predict_windows(wins[11:12]), 200)
    t0 = time.perf_counter()
    gp.predict_windows(wins[:4000])
    report["gp_batched_ms_per_query"] = 1e3 * (time.perf_counter() - t0) / 4000
    print(f"local GP (k=100): fit {report['gp_fit_s']:.1f} s; "
          f"{report['gp_batch1_ms_per_query']:.2f} ms/query at batch 1, "
          f"{report['gp_batched_ms_per_query']:.3f} ms/query batched")

    gd = None
    if not needs_start:          # Γ-difference rows carry no episode start (see train())
        gd = GammaDifferenceMotion(models.observation)
        gd.fit_variance(roles["train"][:20])
        gd.calibrate(roles["validation"])
    forms = {"odometry": models.motion_prior if models.motion_prior.form == "odometry" else None,
             "gamma-difference": gd}
    report["motion_test"] = {}
    print("motion prior, TEST role, integrated from the true start "
          "(position mm / orientation deg / NEES):")
    for name, prior in forms.items():
        if prior is None:
            continue
        errs = motion_errors(prior, test)
        report["motion_test"][name] = errs
        row = "; ".join(f"{h} steps {e['position_rmse_mm']:.2f} mm / "
                        f"{e['orientation_rmse_deg']:.2f}° / {e['nees']:.1f}"
                        for h, e in errs.items())
        print(f"  {name:17s} {row}")
    zero = "; ".join(f"{h} steps {e['zero_position_rmse_mm']:.2f} mm / "
                     f"{e['zero_orientation_rmse_deg']:.2f}°"
                     for h, e in report["motion_test"]["odometry"].items())
    print(f"  {'zero motion':17s} {zero}")

    hist, act, delta = transition_samples(test, models.history)
    zero_rmse = np.sqrt(np.mean(delta ** 2, axis=0))
    names = ("q1", "q2", "L1", "L2", "F1", "F2")
    candidates = {f"{models.transition.backend} (in the set)": models.transition}
    for backend in [b for b in args.transitions.split(",") if b]:
        model = TRANSITION_BACKENDS[backend](models.history)
        t0 = time.perf_counter()
        model.fit(roles["train"], seed=args.seed, validation=roles["validation"])
        report[f"transition_{backend}_fit_s"] = time.perf_counter() - t0
        candidates[f"{backend} (fit {report[f'transition_{backend}_fit_s']:.0f} s)"] = model
    print("transition one-step RMSE on TEST, model/zero change, and NEES (6 dof):")
    report["transition_test"] = {}
    for label, model in candidates.items():
        t0 = time.perf_counter()
        mean, var = model.predict_delta(hist, act)
        ms = 1e3 * (time.perf_counter() - t0) / hist.shape[0]
        rmse = np.sqrt(np.mean((mean - delta) ** 2, axis=0))
        nees = float(np.mean(np.sum((mean - delta) ** 2 / var, axis=1)))
        report["transition_test"][label] = {"rmse": rmse.tolist(),
                                            "zero_rmse": zero_rmse.tolist(), "nees": nees,
                                            "ms_per_row_batched": ms}
        print(f"  {label:24s} " + ", ".join(
            f"{n} {a / b:.2f}" for n, a, b in zip(names, rmse, zero_rmse, strict=True))
            + f"; NEES {nees:.1f}; {ms:.4f} ms/row batched")
    print("  zero-change RMSE: " + ", ".join(
        f"{n} {b:.3g}" for n, b in zip(names, zero_rmse, strict=True)))
    report["loadavg_end"] = __import__("os").getloadavg()
    print(f"load average at the end: {report['loadavg_end']}")
    if args.json:
        from hapticpose.data.store import atomic_write_json

        atomic_write_json(__import__("pathlib").Path(args.json), report)
    print(json.dumps({k: v for k, v in report.items() if not isinstance(v, dict)}, indent=1))


if __name__ == "__main__":
    main()
