"""The residual scale's cross-fit, A/B: its folds and how it pools them, scored held out.

Both calibrations are fitted on the set's own validation role with the start spread of its
train, critic and validation episodes, as `hapticpose train` fits them; they differ only in the
episode folds of the residual scale's cross-fit (`CalibrationConfig.crossfit_folds`: two halves
against five folds) or in how it pools the held-out episodes into one inflation
(`CalibrationConfig.crossfit_pooling`), which sets the level of the covariance every fusing
estimator reports. Each is scored on the set's test
role, with the glance or without. Prints, per folds and estimator, RMSE, coverage95 (joint,
position, θ), NEES, the log-likelihood of the truth and σ's ranking of the error, and the
inflation factors (x, y, θ) each cross-fit gave.

Usage::

    python benchmarks/crossfit_folds.py --models DIR --data .../rollout_plans/cyl30 [--glance]
    python benchmarks/crossfit_folds.py --models DIR --data ... --folds 5 --pooling episodes pooled
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import itertools  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

from _heldout import COLUMNS, arguments, load_split, score_estimators  # noqa: E402

from hapticpose.estimation.calibration import CalibrationConfig, fit_calibration  # noqa: E402
from hapticpose.estimation.calibration_scale import CROSSFIT_POOLINGS  # noqa: E402


def main() -> None:
    """Fit the calibration at each cross-fit folds/pooling pair and print its held-out scores."""
    def extra(ap) -> None:  # noqa: ANN001
        ap.add_argument("--folds", type=int, nargs="+", default=[2, 5],
                        help="cross-fit folds to compare")
        ap.add_argument("--pooling", nargs="+", default=["episodes"],
                        choices=CROSSFIT_POOLINGS, help="cross-fit poolings to compare")

    args = arguments(__doc__.splitlines()[0], extra)
    models, by_role, population, glance = load_split(args)
    print(f"{args.models}: calibration on {len(by_role['validation'])} validation episodes, "
          f"scored on {len(by_role['test'])} test episodes{' with the glance' if glance else ''}")
    out: dict = {}
    for folds, pooling in itertools.product(args.folds, args.pooling):
        t0 = time.perf_counter()
        models.calibration = fit_calibration(
            models, by_role["validation"],
            cfg=CalibrationConfig(seed=args.seed, crossfit_folds=folds, crossfit_pooling=pooling),
            population=population)
        fit_s = time.perf_counter() - t0
        inflation = {kind: models.calibration["validation"][kind]["residual_scale"]
                     ["crossfit_inflation"] for kind in ("causal", "smoother")}
        print(f"\n{folds} folds, {pooling} (fit {fit_s:.1f} s); inflation x, y, θ: " + "; ".join(
            f"{k} " + ", ".join(f"{v:.2f}" for v in f) for k, f in inflation.items()))
        print(f"{'estimator':<14}" + "".join(f"{h:>13}" for _, h in COLUMNS))
        out[f"{folds}/{pooling}"] = {
            "fit_s": fit_s, "inflation": inflation,
            "scores": score_estimators(models, by_role["test"], glance, args.seed, width=14)}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
