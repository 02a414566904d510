"""Stream Γ against the window Γ of the same model set: accuracy per role and rollout cost.

For a set trained with ``hapticpose train --stream-gamma``, prints

  * the position (mm) and orientation (deg) RMSE of both Γ on the set's validation role and on
    the episodes it was not fitted on (the test role), whole episodes read from their first row;
  * the time of Γ on one MPC step's m × H predicted rows (1 thread): the window Γ re-run on
    every predicted window (its shared prefixes computed once, as ``--gamma exact`` does) and
    the stream Γ continued from the current row (``--gamma stream``).

Usage::

    python benchmarks/stream_gamma.py --models DIR --data PATH [--samples 1000] [--horizon 10]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402


def _errors(pred: list[np.ndarray], episodes: list) -> tuple[float, float]:
    """(position RMSE mm, orientation RMSE deg) of per-episode (T, 3) poses, rows pooled."""
    from hapticpose.estimation.metrics import orientation_rmse_deg, position_rmse_mm

    est, truth = np.concatenate(pred), np.concatenate([ep.pose for ep in episodes])
    return position_rmse_mm(est, truth), orientation_rmse_deg(est, truth)


def main(argv: list[str] | None = None) -> int:
    """Print the comparison."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", required=True, type=Path)
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from hapticpose.control.modelset_rollout import ModelSetRolloutModel
    from hapticpose.data import load_episodes
    from hapticpose.estimation.models import ModelSet

    models = ModelSet.load(args.models)
    stream = models.stream_observation
    if stream is None:
        raise SystemExit(f"{args.models}: no stream Γ (train the set with --stream-gamma)")
    episodes = [ep for ep in load_episodes(args.data).episodes if ep.pose is not None]
    roles = models.manifest.get("data", {}).get("roles", {})
    fitted = set().union(*(set(roles.get(r, [])) for r in ("train", "critic", "validation")))
    groups = {"validation": [ep for ep in episodes if ep.content_hash in
                             set(roles.get("validation", []))],
              "test (not fitted on)": [ep for ep in episodes if ep.content_hash not in fitted]}
    glance = models.feature_set.glance
    print(f"{args.models}: feature set {models.feature_set.number}, stream Γ "
          f"{stream.hidden} LSTM units, window Γ {models.observation.backend} "
          f"(w = {models.window})")
    print(f"  {'role':22s} {'episodes':>8s} {'window Γ mm':>12s} {'stream Γ mm':>12s} "
          f"{'window Γ °':>11s} {'stream Γ °':>11s}")
    for name, eps in groups.items():
        if not eps:
            continue
        win = [models.measure(ep.features, ep.pose[0] if glance else None)[0] for ep in eps]
        st = [stream.predict(ep.features, ep.pose[0] if glance else None) for ep in eps]
        (wp, wa), (sp, sa) = _errors(win, eps), _errors(st, eps)
        print(f"  {name:22s} {len(eps):8d} {wp:12.2f} {sp:12.2f} {wa:11.2f} {sa:11.2f}")

    ep = max(episodes, key=len)
    m, h = args.samples, args.horizon
    rollout_model = ModelSetRolloutModel(models, bf16=False)
    length = rollout_model.buffer_length
    g = torch.tensor(np.array(ep.pose[0]), dtype=torch.float32) if glance else None
    rollout_model.begin_episode(ep.features[0])
    t0 = 30
    for row in ep.features[:t0 + 1]:
        rollout_model.advance_stream(row, ep.pose[0] if glance else None)
    rng = np.random.default_rng(0)
    steps = rng.normal(0.0, 0.01, (m, h, 6)) * np.std(ep.features, axis=0)
    predicted = ep.features[t0] + np.cumsum(steps, axis=1)
    traj = torch.as_tensor(np.concatenate(
        [np.repeat(ep.features[None, t0 + 1 - length:t0 + 1], m, 0), predicted], axis=1),
        dtype=torch.float32)
    pred = traj[:, length:]

    def timed(fn) -> float:  # noqa: ANN001
        fn()
        out = []
        for _ in range(args.repeats):
            c = time.perf_counter()
            fn()
            out.append(1000 * (time.perf_counter() - c))
        return statistics.median(out)

    with torch.inference_mode():
        exact = timed(lambda: rollout_model.observe_rollout(traj, length, h, g))
        streamed = timed(lambda: rollout_model.observe_stream(pred, g))
    print(f"  Γ on {m} × {h} predicted rows, 1 thread, float32 (median of {args.repeats}): "
          f"window Γ {exact:.1f} ms, stream Γ {streamed:.1f} ms ({exact / streamed:.1f}×)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
