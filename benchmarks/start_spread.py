"""The start-spread factor, A/B: a set's calibration fitted without and with it, scored held out.

Both calibrations are fitted on the set's own validation role, as `hapticpose train` fits them;
the second also carries the residual scale to the start poses of the set's train, critic and
validation episodes (`hapticpose.estimation.start_spread`). Each is scored on the episodes the
set was not fitted on (its test role), with the glance or without. Prints, per estimator and
calibration, RMSE, coverage95 (joint, position, θ), NEES, the log-likelihood of the truth and
σ's ranking of the error, and each axis's start-spread factor.

Usage::

    python benchmarks/start_spread.py --models DIR --data .../rollout_plans/cyl30 [--glance]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

from hapticpose.data.loader import load_episodes  # noqa: E402
from hapticpose.estimation.calibration import (  # noqa: E402
    POPULATION_ROLES,
    CalibrationConfig,
    fit_calibration,
)
from hapticpose.estimation.episode_runs import build_estimator, run_estimator  # noqa: E402
from hapticpose.estimation.evaluation import score  # noqa: E402
from hapticpose.estimation.models import ModelSet  # noqa: E402

ESTIMATORS = ("pf", "fixed-lag", "smoother")
COLUMNS = (("position_rmse_mm", "RMSE mm"), ("coverage95", "cov95"),
           ("coverage95_position", "pos"), ("coverage95_orientation", "θ"), ("nees", "NEES"),
           ("loglik", "loglik"), ("sigma_spearman", "σ ρ"),
           ("sigma_ratio_top_bottom_fifth", "σ top/bottom"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--glance", action="store_true", help="score with the true first pose")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args()

    warnings.simplefilter("ignore", UserWarning)
    models = ModelSet.load(args.models)
    roles = (models.manifest.get("data") or {}).get("roles") or {}
    missing = [r for r in (*POPULATION_ROLES, "test") if not roles.get(r)]
    if missing:
        raise SystemExit(f"{args.models}: the manifest records no {', '.join(missing)} role")
    episodes = [ep for ep in load_episodes(args.data).episodes if ep.pose is not None]
    by_role = {r: [ep for ep in episodes if ep.content_hash in set(h)] for r, h in roles.items()}
    population = [ep for r in POPULATION_ROLES for ep in by_role[r]]
    glance = args.glance or bool(models.feature_set.glance)
    print(f"{args.models}: calibration on {len(by_role['validation'])} validation episodes, "
          f"population {len(population)}, scored on {len(by_role['test'])} test episodes"
          f"{' with the glance' if glance else ''}")
    out: dict = {}
    for tag, pop in (("without", None), ("with", population)):
        t0 = time.perf_counter()
        models.calibration = fit_calibration(models, by_role["validation"],
                                             cfg=CalibrationConfig(seed=args.seed),
                                             population=pop)
        fit_s = time.perf_counter() - t0
        mode = "residual_scale_glance" if glance and not models.feature_set.glance \
            else "residual_scale"
        factors = {kind: [a.get("factor", 1.0) for a in
                          models.calibration["validation"][kind][mode].get("start_spread", [])]
                   for kind in ("causal", "smoother")}
        out[tag] = {"fit_s": fit_s, "factors": factors, "scores": {}}
        print(f"\n{tag} the start spread (fit {fit_s:.1f} s); factors x, y, θ: "
              + "; ".join(f"{k} " + ", ".join(f"{v:.3f}" for v in f) for k, f in factors.items()
                          if f))
        print(f"{'estimator':<10}" + "".join(f"{h:>13}" for _, h in COLUMNS))
        for name in ESTIMATORS:
            est = build_estimator(name, models, args.seed)
            metrics = score(run_estimator(est, by_role["test"], glance, name), by_role["test"])
            out[tag]["scores"][name] = metrics
            print(f"{name:<10}" + "".join(f"{metrics[k]:>13.3f}" for k, _ in COLUMNS),
                  flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
