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

import json  # noqa: E402
import time  # noqa: E402

from _heldout import COLUMNS, arguments, load_split, score_estimators  # noqa: E402

from hapticpose.estimation.calibration import CalibrationConfig, fit_calibration  # noqa: E402


def main() -> None:
    """Fit the calibration without and with the start spread and print the held-out scores."""
    args = arguments(__doc__.splitlines()[0])
    models, by_role, population, glance = load_split(args)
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
        out[tag]["scores"] = score_estimators(models, by_role["test"], glance, args.seed)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
