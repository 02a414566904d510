"""The smoother's look-ahead, A/B: a set's calibration fitted without and with it, scored held out.

Both calibrations are fitted on the set's own validation role with the start spread of its
train, critic and validation episodes, as `hapticpose train` fits them; the second also chooses
the smoother's look-ahead (`hapticpose.estimation.calibration.choose_lookahead`). The smoother
of each, and the causal estimators once (the look-ahead does not touch them), are scored on the
set's test role, with the glance or without. Prints RMSE, coverage95 (joint, position, θ), NEES,
the log-likelihood of the truth, σ's ranking of the error and the chosen horizon.

Usage::

    python benchmarks/lookahead.py --models DIR --data .../rollout_plans/cyl30 [--glance]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import time  # noqa: E402

from _heldout import COLUMNS, ESTIMATORS, arguments, load_split, score_row  # noqa: E402

from hapticpose.estimation.calibration import CalibrationConfig, fit_calibration  # noqa: E402
from hapticpose.estimation.episode_runs import build_estimator, run_estimator  # noqa: E402
from hapticpose.estimation.evaluation import score  # noqa: E402


def main() -> None:
    args = arguments(__doc__.splitlines()[0])
    models, by_role, population, glance = load_split(args)
    test = by_role["test"]
    print(f"{args.models}: calibration on {len(by_role['validation'])} validation episodes, "
          f"scored on {len(test)} test episodes{' with the glance' if glance else ''}")
    print(f"{'':<28}" + "".join(f"{h:>13}" for _, h in COLUMNS))
    out: dict = {}
    for tag, lookahead in (("whole episode", False), ("look-ahead", True)):
        t0 = time.perf_counter()
        models.calibration = fit_calibration(
            models, by_role["validation"], cfg=CalibrationConfig(seed=args.seed,
                                                                 lookahead=lookahead),
            population=population)
        fit_s = time.perf_counter() - t0
        chosen = (models.calibration["validation"]["smoother"].get("lookahead") or {})
        names = ("smoother",) if lookahead else ESTIMATORS
        out[tag] = {"fit_s": fit_s, "lookahead": chosen, "scores": {}}
        for name in names:
            est = build_estimator(name, models, args.seed)
            metrics = score(run_estimator(est, test, glance, name), test)
            out[tag]["scores"][name] = metrics
            label = f"{name}, {tag}" if name == "smoother" else name
            print(score_row(label, metrics, 28), flush=True)
        if lookahead:
            print(f"look-ahead chosen: {chosen.get('steps')} steps "
                  f"({chosen.get('seconds', 0.0) or 0.0:.1f} s); calibration {fit_s:.1f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
