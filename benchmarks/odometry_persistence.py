"""How persistent the motion prior's error is: its h-step sums against the variance it claims.

The fusion graph takes the motion prior's per-step errors as independent, so the variance of a
sum of h steps is the sum of the h variances. The motion prior's σ factor is fitted so that
10-step sums have a unit normalised square (`MotionPrior.calibrate`). This prints, per role of
the set and per axis, the mean and median of e² / v over every start row (drop rows trimmed),
e the error of the prior's summed steps against the true displacement and v the summed
calibrated variance, for horizons h from 1 to 160 steps. Independent errors give a flat profile
(1 at every h); a profile that keeps rising past h = 10 is error the graph takes for noise that
averages out but that persists (a drift), which a long smoothing window integrates.

The last column is the exponent α of the mean's growth, e² ∝ h^α between h = 10 and h = 80
(α = 1: independent steps; 2: a constant velocity error).

Usage::

    python benchmarks/odometry_persistence.py --models DIR --data .../rollout_plans/cyl30
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from hapticpose.data.episode import wrap_angle  # noqa: E402
from hapticpose.data.loader import load_episodes  # noqa: E402
from hapticpose.estimation.models import ModelSet  # noqa: E402
from hapticpose.estimation.motion import span_errors  # noqa: E402

HORIZONS = (1, 5, 10, 20, 40, 80, 160)
AXES = ("x", "y", "θ")


def persistence(prior, episodes) -> dict[int, np.ndarray]:  # noqa: ANN001
    """``{h: (n, 3) e² / v}`` over every start row of ``episodes`` with h steps after it."""
    out = {}
    for h, (err, _, variance) in span_errors(prior, episodes, HORIZONS).items():
        err = err.copy()
        err[:, 2] = wrap_angle(err[:, 2])
        out[h] = err ** 2 / variance
    return out


def main() -> None:
    """Print the profile of every role the set records."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--roles", default="validation,test",
                    help="comma-separated roles of the set's manifest")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    models = ModelSet.load(args.models)
    roles = (models.manifest.get("data") or {}).get("roles") or {}
    episodes = [ep for ep in load_episodes(args.data, progress=False).episodes
                if ep.pose is not None]
    report = {}
    for role in args.roles.split(","):
        hashes = set(roles.get(role) or ())
        eps = [ep for ep in episodes if ep.content_hash in hashes]
        if not eps:
            print(f"{role}: no episode of this role in --data")
            continue
        ratio = persistence(models.motion_prior, eps)
        print(f"{role}: {len(eps)} episodes; e² / v of h-step sums (1 = as the graph assumes), "
              "mean (median)")
        print("  axis " + "".join(f"{'h=' + str(h):>15}" for h in ratio) + "      α (10→80)")
        report[role] = {"episodes": len(eps), "axes": {}}
        for a, name in enumerate(AXES):
            means = {h: float(r[:, a].mean()) for h, r in ratio.items()}
            medians = {h: float(np.median(r[:, a])) for h, r in ratio.items()}
            alpha = None
            if 10 in means and 80 in means:
                alpha = 1.0 + float(np.log(means[80] / means[10]) / np.log(8.0))
            cells = "".join(f"{means[h]:>8.2f} ({medians[h]:4.2f})" for h in ratio)
            print(f"  {name:4s} {cells}   {'' if alpha is None else f'{alpha:6.2f}'}")
            report[role]["axes"][name] = {"mean": means, "median": medians, "alpha": alpha}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
