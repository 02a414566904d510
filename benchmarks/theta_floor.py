"""The θ variance floored at Γ's own θ spread, A/B.

A set's calibration fitted on its validation role without the floor and with it offered, scored
on its test role.

Γ regresses (cos θ, sin θ); the length ρ of its output is the mean resultant length of θ given
the window, and −2 ln ρ the variance of the wrapped normal with that length
(`ModelSet.measure_with(..., theta_floor=True)` raises the critic's θ variance to it). The
calibration keeps the floor only where it fits the validation episodes better by more than one
standard error (`hapticpose.estimation.calibration.choose_theta_floor`). Both calibrations use
the start spread of the set's train, critic and validation episodes, as `hapticpose train`
fits them. Prints, per calibration and estimator, RMSE, coverage95 (joint, position, θ), NEES,
the log-likelihood of the truth and σ's ranking of the error, and whether the floor was kept.
``--force`` keeps the floor whatever the choice says (what the choice had to find).

Usage::

    python benchmarks/theta_floor.py --models DIR --data .../rollout_plans/crescent [--glance]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import time  # noqa: E402

from _heldout import COLUMNS, ESTIMATORS, arguments, load_split, score_row  # noqa: E402

import hapticpose.estimation.calibration as calibration  # noqa: E402
from hapticpose.estimation.episode_runs import build_estimator, run_estimator  # noqa: E402
from hapticpose.estimation.evaluation import score  # noqa: E402


def main() -> None:
    """Print each estimator under the calibration without and with the floor offered."""
    def extra(ap) -> None:  # noqa: ANN001
        ap.add_argument("--force", action="store_true",
                        help="keep the floor in the second calibration whatever it scores")
        ap.add_argument("--variants", nargs="+", default=["critic", "offered"],
                        choices=["critic", "offered"],
                        help="critic: no floor; offered: the calibration chooses (default: both)")

    args = arguments(__doc__.splitlines()[0], extra)
    models, by_role, population, glance = load_split(args)
    test = by_role["test"]
    print(f"{args.models}: calibration on {len(by_role['validation'])} validation episodes, "
          f"scored on {len(test)} test episodes{' with the glance' if glance else ''}")
    print(f"{'':<22}" + "".join(f"{h:>13}" for _, h in COLUMNS))
    if args.force:
        calibration.choose_theta_floor = lambda *a, **k: (True, {"theta_floor": True,
                                                                 "forced": True})
    out: dict = {}
    for variant in args.variants:
        t0 = time.perf_counter()
        models.calibration = calibration.fit_calibration(
            models, by_role["validation"],
            cfg=calibration.CalibrationConfig(seed=args.seed,
                                              theta_floor=variant == "offered"),
            population=population)
        fit_s = time.perf_counter() - t0
        report = models.calibration["validation"].get("theta_floor")
        out[variant] = {"fit_s": fit_s, "theta_floor": models.theta_floor, "choice": report,
                        "scores": {}}
        for name in ESTIMATORS:
            metrics = score(run_estimator(build_estimator(name, models, args.seed), test,
                                          glance, name), test)
            out[variant]["scores"][name] = metrics
            print(score_row(f"{name}, {variant}", metrics, 22), flush=True)
        print(f"  {variant}: calibration {fit_s:.1f} s; θ floor kept: {models.theta_floor}"
              + ("" if not report or "gain_per_theta_step" not in report else
                 f" (gain {report['gain_per_theta_step']:+.4f} ± "
                 f"{report['se_per_theta_step']:.4f} per θ step on validation)"), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
