"""How much of the future helps the smoother: position RMSE against the look-ahead horizon.

The batch smoother sees every row of an episode; a smoother with a look-ahead of L rows
estimates row t from rows ≤ t + L only (L = 0 is the filter). Under a correct model the error
can only fall as L grows; where it turns back up before the episode's end, the model is wrong
at long range (the odometry's and Γ's slowly varying errors are not what the graph assumes), and
the batch smoother (L = ∞) loses to a bounded look-ahead.

Every horizon runs in one pass of the fixed-lag smoother (`FixedLagCore`, lag longer than the
largest L) at the model set's own *smoother* calibration: after row t is fused, the estimate of
row t − L is read; rows within L of the end take the final window's estimate. The batch column
is `smooth_arrays` on the same arrays. Episodes of the set's validation role (where a horizon
would be chosen) and test role (where it would be judged) are scored separately.

Usage::

    python benchmarks/smoother_horizon.py --models DIR --data PATH [--horizons 0,10,40,80,160]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from hapticpose.data.loader import load_episodes
from hapticpose.estimation.fusion import FusionConfig, fusion_config_for, model_arrays, run_causal
from hapticpose.estimation.models import ModelSet
from hapticpose.estimation.smoothers.batch import BatchSmootherConfig, smooth_arrays
from hapticpose.estimation.smoothers.fixed_lag import FixedLagConfig, FixedLagCore
from hapticpose.factors.pose_factors import pose_key


def horizon_positions(arrays, fusion: FusionConfig, horizons: list[int]) -> dict[int, np.ndarray]:
    """(T, 2) position estimates of every row for each look-ahead in ``horizons`` (rows)."""
    T = len(arrays)
    core = FixedLagCore(FixedLagConfig(fusion=fusion,
                                       lag_s=(max(horizons) + 3) * 2.0 * arrays.dt_s))
    core.reset(None)
    est = {L: np.full((T, 2), np.nan) for L in horizons}

    def read(t: int) -> None:
        for L in horizons:
            if t >= L:
                est[L][t - L] = np.asarray(core.smoother.calculateEstimatePoint3(
                    pose_key(t - L)))[:2]

    run_causal(core, arrays, read)
    for L in horizons:  # the last L rows: what the final window says of them
        for t in range(max(0, T - L), T):
            est[L][t] = np.asarray(core.smoother.calculateEstimatePoint3(pose_key(t)))[:2]
    return est


def main(argv: list[str] | None = None) -> None:
    """Print position RMSE per look-ahead horizon, validation and test roles."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", required=True, help="a trained, calibrated model set")
    p.add_argument("--data", required=True, nargs="+", help="the set's labelled episodes")
    p.add_argument("--horizons", default="0,10,40,80,160",
                   help="look-ahead horizons in rows, comma-separated (default %(default)s)")
    p.add_argument("--roles", default="validation,test")
    a = p.parse_args(argv)
    warnings.simplefilter("ignore", UserWarning)
    horizons = sorted({int(h) for h in a.horizons.split(",")})
    if horizons[0] < 0:
        raise SystemExit("horizons must be >= 0 rows")
    models = ModelSet.load(a.models)
    episodes = load_episodes(a.data, progress=False).episodes
    roles = models.manifest["data"]["roles"]
    fusion = FusionConfig.from_options(fusion_config_for(models, "smoother"))
    print(f"smoother look-ahead, {a.models}: position RMSE (mm) by horizon (rows), smoother "
          f"calibration; 'batch' = every row")
    for role in a.roles.split(","):
        chosen = [e for e in episodes if e.content_hash in set(roles.get(role, []))
                  and e.pose is not None]
        if not chosen:
            print(f"  {role}: no episodes of this role in --data")
            continue
        se = {L: 0.0 for L in horizons}
        se_batch, rows, start = 0.0, 0, time.perf_counter()
        for ep in chosen:
            arrays = model_arrays(models, ep, None, fusion)
            for L, pos in horizon_positions(arrays, fusion, horizons).items():
                se[L] += float(np.sum((pos - ep.pose[:, :2]) ** 2))
            mean, _ = smooth_arrays(arrays, BatchSmootherConfig(fusion=fusion))
            se_batch += float(np.sum((mean[:, :2] - ep.pose[:, :2]) ** 2))
            rows += len(ep)
        cells = "  ".join(f"{L}: {np.sqrt(v / rows):.3f}" for L, v in se.items())
        best = min(se, key=se.get)
        print(f"  {role:<10} {len(chosen):>3} episodes {rows:>6} rows  {cells}  batch: "
              f"{np.sqrt(se_batch / rows):.3f}   best horizon {best} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
