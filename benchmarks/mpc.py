"""Benchmark: one MPC step (m = 1000, H = 10, estimator update included) vs pytorch_mppi.

Replays the features of a logged episode through the online estimator and a controller (the
actions are computed, not applied — this times the decision, not the hand), and times
``estimator.step + controller.act`` per step. In the same run, pytorch_mppi's `MPPI` is driven
with the same learned models (transition in feature space, Γ + critic on every predicted state,
the MPC-Critic cost), the same sample count and horizon, and the same estimator update — twice:
through the models' own torch code (`ModelSetRolloutModel(..., fast_layers=False)`: the models as
a pytorch_mppi user would call them), and through our rollout layers (the fused transition
ensemble and folded critic that our controllers use, so that only the sampler and its loop
differ). Each speed-up is printed against both. Our controllers are timed twice: with the
estimator in this process (update, then decision) and with it in a child process
(`EstimatorProcess`: its update overlaps the controller's rollout, as ``hapticpose reach
--estimator-process`` runs; ``--no-estimator-process`` skips these rows).

    /work/venv/bin/python benchmarks/mpc.py --models DIR [--data PATH] [--steps 40] \
        [--gamma linear,exact]

``--floor`` also counts each controller's torch FLOPs of one step (`FlopCounterMode`, with
the oneDNN LSTM's gate products added) and prints the time they take at this core's float32
matmul peak, measured in the same run: no implementation of the same function runs faster on
this CPU, so a target below it cannot be met here.

pytorch_mppi is a benchmark-only extra (``pip install pytorch_mppi``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch


def _episodes(args: argparse.Namespace) -> list:
    """Episodes of ``--data`` (or fresh sim ones); the first is replayed, all give the band."""
    from hapticpose.data import load_episodes

    if args.data:
        eps = [e for e in load_episodes(args.data).episodes if len(e.time) > args.steps + 5]
        if eps:
            return eps
    from hapticpose.drivers.sim.collect import CollectConfig, iter_episodes

    eps = [ep for ep in iter_episodes(CollectConfig(object_name=args.object, episodes=20,
                                                    seed=args.seed, progress=False))
           if len(ep.time) > args.steps + 5]
    if not eps:
        raise SystemExit("no episode long enough to benchmark")
    return eps


def _episode(args: argparse.Namespace):  # noqa: ANN202
    return _episodes(args)[0]


def _time_loop(estimator, decide, episode, steps: int, warmup: int = 3, glance=None
               ) -> tuple[list, list, list]:
    """Per-step (wall ms, estimator wall ms, process CPU ms) for ``steps`` steps after ``warmup``.

    The CPU time of this process is reported beside the wall time because the benchmark box is
    shared: with one torch thread, CPU time is what the step costs on a core of its own.
    """
    estimator.reset(glance=glance)
    total, est, cpu = [], [], []
    prev = None
    for t in range(steps + warmup):
        f = episode.features[t]
        c0 = time.process_time()
        t0 = time.perf_counter()
        mean, cov = estimator.step(f, prev)
        t1 = time.perf_counter()
        decide(f, mean, cov)
        t2 = time.perf_counter()
        c2 = time.process_time()
        prev = episode.action[t]
        if t >= warmup:
            total.append(1000 * (t2 - t0))
            est.append(1000 * (t1 - t0))
            cpu.append(1000 * (c2 - c0))
    return total, est, cpu


def _time_overlapped(process, controller, episode, steps: int, warmup: int = 3, glance=None
                     ) -> tuple[list, list]:
    """Per-step wall ms of submit → ``controller.prepare`` → collect → act (estimator process).

    The step is the same work as in `_time_loop`, with the estimator's update running in its
    child process while the controller rolls out (what ``hapticpose reach
    --estimator-process`` does). CPU time is not reported: the child's is not this process's.
    """
    process.reset(glance)
    total = []
    prev = None
    for t in range(steps + warmup):
        f = episode.features[t]
        t0 = time.perf_counter()
        process.submit(f, prev)
        controller.prepare(f)
        mean, cov = process.collect()
        controller.act(f, mean, cov)
        t1 = time.perf_counter()
        prev = episode.action[t]
        if t >= warmup:
            total.append(1000 * (t1 - t0))
    return total, [float("nan")] * len(total)


def _pytorch_mppi(model, goal: torch.Tensor, samples: int, horizon: int, low, high, seed: int,
                  gamma_mode: str = "exact", glance: torch.Tensor | None = None):
    """pytorch_mppi's MPPI over the same RolloutModel; returns decide(features, mean, cov).

    ``gamma_mode="linear"`` gives it the same linearised Γ as our controllers (re-taken every
    step);
    ``glance`` (3,) is passed to Γ and the critic for glance feature sets.
    """
    from pytorch_mppi import MPPI

    from hapticpose.control.feature_buffer import FeatureBuffer
    from hapticpose.control.linearize import linearize_observe

    length, k1, w = model.buffer_length, model.history + 1, model.window
    nx = length * 6
    shift = torch.zeros(2)
    lin: list = [None]

    def dynamics(state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        s = state.view(-1, length, 6)
        nxt = s[:, -1] + model.transition(s[:, -k1:], u)
        return torch.cat([s[:, 1:], nxt[:, None]], 1).reshape(-1, nx)

    def running_cost(state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        win = state.view(-1, length, 6)[:, -w:]
        g = None if glance is None else glance.reshape(1, 3).expand(len(win), 3)
        pos = (model.observe(win, g) if lin[0] is None else lin[0](win))[:, :2] + shift
        sig = model.critic_sigma(win, g)
        return 0.8 * ((pos - goal) ** 2).sum(-1) + 0.2 * (sig[:, 0] ** 2 + sig[:, 1] ** 2)

    span = torch.as_tensor(high - low, dtype=torch.float32)
    torch.manual_seed(seed)
    ctrl = MPPI(dynamics, running_cost, nx, noise_sigma=torch.diag((0.3 * span) ** 2),
                num_samples=samples, horizon=horizon, lambda_=1.0,
                u_min=torch.as_tensor(low, dtype=torch.float32),
                u_max=torch.as_tensor(high, dtype=torch.float32), device="cpu")
    buf = FeatureBuffer(length)

    def decide(f, mean, cov):  # noqa: ANN001, ANN202
        if buf.empty:
            model.begin_episode(f)
        buf.push(f)
        b = buf.tensor()
        with torch.inference_mode():
            if gamma_mode == "linear":
                lin[0] = linearize_observe(model, b, glance)
                now = lin[0].pose[:2]
            else:
                now = model.observe(b[-w:].unsqueeze(0),
                                    None if glance is None else glance.reshape(1, 3))[0, :2]
            shift.copy_(torch.as_tensor(mean[:2], dtype=torch.float32) - now)
            return ctrl.command(b.reshape(-1)).numpy()

    return decide


def _lstm_layer_flops(input_shape, w_ih, w_hh, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of one oneDNN LSTM layer's gate products, 2·T·B·4H·(I + H) (pointwise not counted).

    `FlopCounterMode` has no formula for ``aten.mkldnn_rnn_layer`` (what a CPU ``nn.LSTM`` runs);
    its input is (T, B, I) or (B, T, I), its weights (4H, I) and (4H, H).
    """
    return 2 * input_shape[0] * input_shape[1] * w_ih[0] * (w_ih[1] + w_hh[1])


def _step_flops(estimator, decide, episode, warmup: int = 3, glance=None) -> int:
    """Torch FLOPs of one ``estimator.step + decide`` after ``warmup`` steps (numpy not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    def step(t: int) -> None:
        f = episode.features[t]
        mean, cov = estimator.step(f, None if t == 0 else episode.action[t - 1])
        decide(f, mean, cov)

    estimator.reset(glance=glance)
    for t in range(warmup):
        step(t)
    counter = FlopCounterMode(display=False, custom_mapping={
        torch.ops.aten.mkldnn_rnn_layer: _lstm_layer_flops})
    with counter:
        step(warmup)
    return int(counter.get_total_flops())


def _matmul_peak_gflops(repeats: int = 5) -> float:
    """This core's float32 matmul rate at the current torch thread count, GFLOP/s.

    The best of large square products: no layer of a rollout runs faster than this, so FLOPs
    over it bound a step's time from below.
    """
    best = 0.0
    gen = torch.Generator().manual_seed(0)
    for n in (1024, 2048):
        a = torch.randn((n, n), generator=gen)
        b = torch.randn((n, n), generator=gen)
        a @ b
        for _ in range(repeats):
            t0 = time.perf_counter()
            a @ b
            best = max(best, 2 * n ** 3 / (time.perf_counter() - t0) / 1e9)
    return best


#: ms per MPC-cov step the issues set per Γ mode (m = 1000, H = 10, 1 thread).
TARGET_MS = {"linear": 12.0, "exact": 40.0, "exact-windows": 40.0, "stream": 25.0}

REF_FAST = "pytorch_mppi MPPI (MPC-Critic cost, our fast layers)"
REF_STOCK = "pytorch_mppi MPPI (MPC-Critic cost, models' own torch)"


def main(argv: list[str] | None = None) -> int:
    """Print ms per MPC step for our controllers and pytorch_mppi."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", required=True, type=Path)
    p.add_argument("--data", nargs="*", type=Path, default=())
    p.add_argument("--object", default="cyl30")
    p.add_argument("--estimator", default="pf")
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--rounds", type=int, default=5,
                   help="rounds; each runs every controller for --steps steps, in turn")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fp32", action="store_true",
                   help="float32 networks (default: bf16 autocast where the CPU has native bf16)")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast even without native bf16")
    p.add_argument("--no-estimator-process", action="store_true",
                   help="skip the rows with the estimator in a child process (overlapped)")
    p.add_argument("--floor", action="store_true",
                   help="also count each controller's torch FLOPs per step and print the time "
                        "they take at this core's float32 matmul peak (a lower bound)")
    p.add_argument("--gamma", default=None,
                   help="Γ modes to time, comma-separated (exact: the network on every "
                        "predicted window, an LSTM Γ's shared prefixes computed once; "
                        "exact-windows: the same function re-run window by window; linear: its "
                        "expansion about the current window; stream: the set's stateful Γ "
                        "carried along the episode). Default: linear,exact,exact-windows, and "
                        "stream where the set has a stream Γ")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    from hapticpose.control.modelset_rollout import ModelSetRolloutModel, native_bf16
    from hapticpose.control.mpc import MPCConfig, RandomShootingMPC
    from hapticpose.control.mpc_cov import CovarianceAwareMPC, MPCCovConfig
    from hapticpose.control.reach import ReachConfig, feature_band
    from hapticpose.drivers.base import Hand
    from hapticpose.estimation.models import ModelSet
    from hapticpose.estimation.registry import make_estimator

    models = ModelSet.load(args.models)
    if args.gamma is None:
        args.gamma = "linear,exact,exact-windows" + (
            ",stream" if models.stream_observation is not None else "")
    bf16 = args.bf16 or (not args.fp32 and native_bf16())
    model = ModelSetRolloutModel(models, bf16=bf16)
    stock = ModelSetRolloutModel(models, bf16=bf16, fast_layers=False)
    windows = ModelSetRolloutModel(models, bf16=bf16, prefix_gamma=False)
    episodes = _episodes(args)
    episode = episodes[0]
    # glance feature sets (8/9) get the replayed episode's true first pose, as a reach does
    glance = episode.pose[0].copy() if getattr(models.feature_set, "glance", False) else None
    glance_t = None if glance is None else torch.as_tensor(glance, dtype=torch.float32)
    band = feature_band(episodes)
    estimator = make_estimator(args.estimator, models, seed=args.seed)
    low, high = Hand.action_low, Hand.action_high
    goal = episode.pose[0, :2] + np.array([8.0, 4.0])
    m, h = args.samples, args.horizon
    process = None
    if not args.no_estimator_process:
        from hapticpose.control.estimator_process import EstimatorProcess

        process = EstimatorProcess(args.models, args.estimator, seed=args.seed,
                                   threads=args.threads)

    rows: list[tuple[str, str, list, list]] = []     # (Γ mode, name, wall ms, CPU ms)
    per_round: dict[tuple[str, str], list[float]] = {}  # median wall ms of each round
    est_only = []
    flops: dict[tuple[str, str], int] = {}            # torch FLOPs of one step
    def ours(mode: str) -> tuple:
        """(MPC-Critic, MPC-cov) for Γ mode ``mode``; MPC-cov with the load band, as in reach."""
        gamma_mode, mdl = ("exact", windows) if mode == "exact-windows" else (mode, model)
        cov = CovarianceAwareMPC(mdl, MPCCovConfig(samples=m, horizon=h, gamma_mode=gamma_mode,
                                                   seed=args.seed), low, high)
        cov.set_feature_band(band[0], band[1], ReachConfig.band_weight_mm2)
        return RandomShootingMPC(mdl, MPCConfig(samples=m, horizon=h, w1=0.8, w2=0.2,
                                                gamma_mode=gamma_mode, seed=args.seed),
                                 low, high), cov

    for mode in args.gamma.split(","):
        critic, cov = ours(mode)
        deciders = {"MPC-Critic (ours, random shooting)": critic,
                    "MPC-cov (ours, MPPI + expected cost)": cov}
        if process is not None:
            critic, cov = ours(mode)
            deciders |= {"MPC-Critic (ours, estimator process)": critic,
                         "MPC-cov (ours, estimator process)": cov}
        # a generic sampler cannot carry a recurrent state along its rollouts: no reference
        try:
            if mode == "stream":
                raise LookupError
            # pytorch_mppi twice: on our rollout layers (the same kernels as our controllers, so
            # only the sampler and loop differ) and on the models' own torch code (the models as
            # a pytorch_mppi user would call them).
            for label, rollout_model in ((REF_FAST, model), (REF_STOCK, stock)):
                deciders[label] = _pytorch_mppi(
                    rollout_model, torch.as_tensor(goal, dtype=torch.float32), m, h, low, high,
                    args.seed, gamma_mode="linear" if mode == "linear" else "exact",
                    glance=glance_t)
        except ImportError:
            print("pytorch_mppi not installed: pip install pytorch_mppi", file=sys.stderr)
        except LookupError:
            pass
        if args.floor:
            for name, d in deciders.items():
                if "estimator process" in name:
                    continue                  # the same arithmetic as the in-process row
                if hasattr(d, "reset"):
                    d.reset(goal, glance)
                flops[(mode, name)] = _step_flops(estimator, getattr(d, "act", d), episode,
                                                  glance=glance)
        timed: dict[str, tuple[list, list]] = {name: ([], []) for name in deciders}
        # Rounds interleave the controllers: this box's speed drifts by ±30-50 % over tens of
        # seconds, and a ratio is only meaningful between runs that saw the same conditions.
        for _ in range(args.rounds):
            for name, d in deciders.items():
                if hasattr(d, "reset"):
                    d.reset(goal, glance)
                if "estimator process" in name:
                    total, cpu = _time_overlapped(process, d, episode, args.steps, glance=glance)
                    est = []
                else:
                    total, est, cpu = _time_loop(estimator, getattr(d, "act", d), episode,
                                                 args.steps, glance=glance)
                timed[name][0].extend(total)
                timed[name][1].extend(cpu)
                per_round.setdefault((mode, name), []).append(statistics.median(total))
                est_only += est
        for name, (total, cpu) in timed.items():
            rows.append((mode, name, total, cpu))

    import os

    print(f"one control step, m = {m}, H = {h}, estimator '{args.estimator}' update included, "
          f"torch threads {args.threads}, {'bf16 autocast' if bf16 else 'float32'} networks,"
          f" {args.rounds} rounds × {args.steps} steps of '{episode.name}', load average "
          f"{os.getloadavg()[0]:.1f}")
    print(f"  estimator update alone: median {statistics.median(est_only):.2f} ms wall")
    print(f"  {'Γ':13s} {'controller':55s} {'wall med':>9s} {'wall p90':>9s} {'CPU med':>8s}  "
          "target (ms)")
    if process is not None:
        process.close()
    for mode, name, t, c in rows:
        target = TARGET_MS.get(mode, 40.0)
        verdict = "OK" if statistics.median(t) <= target else (
            "OK on CPU time" if statistics.median(c) <= target else "MISS")
        verdict = f"≤ {target:.0f}: {verdict}"
        print(f"  {mode:13s} {name:55s} {statistics.median(t):9.2f} {np.quantile(t, 0.9):9.2f} "
              f"{statistics.median(c):8.2f}  {verdict}")
    for mode in args.gamma.split(","):
        refs = [r for r in rows if r[0] == mode and r[1].startswith("pytorch_mppi")]
        for ref in refs:
            ref_t, ref_c = statistics.median(ref[2]), statistics.median(ref[3])
            ref_rounds = per_round[(mode, ref[1])]
            for _, name, t, c in (r for r in rows if r[0] == mode and r not in refs):
                ratios = [a / b for a, b in zip(ref_rounds, per_round[(mode, name)], strict=True)]
                print(f"  Γ {mode}: {name} over {ref[1].replace('pytorch_mppi MPPI ', '')}: "
                      f"{ref_t / statistics.median(t):.2f}× wall, "
                      f"{ref_c / statistics.median(c):.2f}× CPU; per round "
                      f"{min(ratios):.2f}–{max(ratios):.2f}× (target ≥ 1.5×)")
    # pytorch_mppi cannot carry a recurrent state along its rollouts: the stream Γ's controllers
    # are set against its exact-Γ runs, the nearest thing it can run (a different Γ: say so)
    exact_refs = [r for r in rows if r[0] == "exact" and r[1].startswith("pytorch_mppi")]
    for ref in exact_refs:
        for _, name, t, c in (r for r in rows if r[0] == "stream"):
            print(f"  Γ stream: {name} over exact-Γ {ref[1].replace('pytorch_mppi MPPI ', '')}"
                  f" (a generic sampler cannot carry the stream Γ's state): "
                  f"{statistics.median(ref[2]) / statistics.median(t):.2f}× wall, "
                  f"{statistics.median(ref[3]) / statistics.median(c):.2f}× CPU")
    if flops:
        peak = _matmul_peak_gflops()
        print(f"  arithmetic floor: torch FLOPs of one step (estimator update included; numpy "
              f"and pointwise gate ops not counted) at this core's float32 matmul peak, "
              f"{peak:.1f} GFLOP/s")
        for (mode, name), n in flops.items():
            floor = n / peak / 1e6
            measured = statistics.median(next(r[2] for r in rows if r[:2] == (mode, name)))
            line = (f"  {mode:13s} {name:55s} {n / 1e9:6.3f} GFLOP ≥ {floor:6.2f} ms "
                    f"(measured {measured:.2f}, {100 * floor / measured:.0f} % of peak)")
            if name.startswith("MPC-cov"):
                target = TARGET_MS.get(mode, 40.0)
                line += (f"; target {target:.0f} ms " +
                         ("below the floor" if target < floor else "above the floor"))
            print(line)
    print("  per-round medians (wall ms): " + "; ".join(
        f"{name} [{mode}] " + ", ".join(f"{v:.1f}" for v in vals)
        for (mode, name), vals in per_round.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
