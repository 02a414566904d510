"""The smoother's look-ahead, A/B: a set's calibration fitted without and with it, scored held out.

Both calibrations are fitted on the set's own validation role with the start spread of its
train, critic and validation episodes, as `hapticpose train` fits them; the second also chooses
the smoother's look-ahead (`hapticpose.estimation.calibration.choose_lookahead`). The smoother
of each, and the causal estimators once (the look-ahead does not touch them), are scored on the
set's test role, with the glance or without. Prints RMSE, coverage95 (joint, position, θ), NEES,
the log-likelihood of the truth, σ's ranking of the error and the chosen horizon.

``--sweep`` then also forces every candidate horizon (0, the filter, up to the whole episode)
on the look-ahead calibration and scores the smoother at each on the validation and the test
role: what the choice had to find. The residual scale stays the one fitted at the chosen
horizon, so coverage and log-likelihood away from it are only indicative; the RMSE does not
depend on it.

Usage::

    python benchmarks/lookahead.py --models DIR --data .../rollout_plans/cyl30 [--glance] [--sweep]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import copy  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _heldout import COLUMNS, ESTIMATORS, arguments, load_split, score_row  # noqa: E402

from hapticpose.estimation.calibration import (  # noqa: E402
    LOOKAHEAD_STEPS,
    CalibrationConfig,
    fit_calibration,
)
from hapticpose.estimation.episode_runs import build_estimator, run_estimator  # noqa: E402
from hapticpose.estimation.evaluation import score  # noqa: E402


def sweep(models, by_role: dict[str, list], glance: bool, seed: int) -> dict:
    """The smoother at every candidate horizon, forced, on the validation and test roles."""
    base = copy.deepcopy(models.calibration)
    step_s = float(np.median(np.concatenate([np.diff(ep.time) for ep in by_role["validation"]])))
    out: dict = {}
    for role in ("validation", "test"):
        episodes = by_role[role]
        for steps in (0, *LOOKAHEAD_STEPS, None):
            models.calibration = copy.deepcopy(base)
            fusion = models.calibration["estimators"]["smoother"]["fusion"]
            fusion.pop("lookahead_s", None)
            if steps is not None:
                fusion["lookahead_s"] = steps * step_s
            est = build_estimator("smoother", models, seed)
            metrics = score(run_estimator(est, episodes, glance, "smoother"), episodes)
            label = f"{role}, L = {'whole' if steps is None else steps}"
            out[label] = metrics
            print(score_row(label, metrics, 28), flush=True)
    models.calibration = base
    return out


def main() -> None:
    """Fit the calibration without and with the look-ahead and print the held-out scores."""
    args = arguments(__doc__.splitlines()[0], lambda ap: ap.add_argument(
        "--sweep", action="store_true", help="also score the smoother at every horizon, forced"))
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
    if args.sweep:
        print("the smoother at every horizon, forced (L steps; residual scale of the chosen L)")
        out["sweep"] = sweep(models, by_role, glance, args.seed)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
