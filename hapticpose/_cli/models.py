"""``hapticpose train / estimate / evaluate`` (contracts in docs/cli.md)."""

from __future__ import annotations

import argparse
import math

from hapticpose._cli.common import (
    COUNT0,
    COUNT1,
    SEED,
    SKIP_BAD_HELP,
    int_range,
    name_list,
    print_session_offset,
    stderr_console,
    stdout_console,
    write_json,
)
from hapticpose._cli.live import (
    ParticleTap,
    add_rerun_args,
    log_estimate_file,
    open_view,
    trajectory_logger,
)
from hapticpose._cli.parallel_args import add_parallel_arguments, parallel_config, start_workers
from hapticpose.data.features import FEATURE_SETS
from hapticpose.parallel import task_error_line

#: A feature set number of the paper's Table I (the keys of `FEATURE_SETS`).
FEATURE_SET = int_range(min(FEATURE_SETS), max(FEATURE_SETS))

# the library validates the name: importing its list here would load numpy and scipy
CROSSFIT_POOLING_HELP = ("how the calibration's cross-fit pools held-out episodes into the "
                         "covariance's level: episodes (default: the mean of per-episode ratios) "
                         "or pooled (their ratio of sums; for data with a few heavy-tailed "
                         "episodes, such as simulated drops; docs/calibration.md)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the model commands."""
    p = sub.add_parser("train", help="train observation, critic and transition models")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH")
    p.add_argument("--object", default=None, metavar="NAME")
    p.add_argument("--features", type=FEATURE_SET, default=7, metavar="N",
                   help=f"feature set {min(FEATURE_SETS)}-{max(FEATURE_SETS)}")
    p.add_argument("--observation", choices=("gp", "mlp", "lstm"), default="lstm")
    p.add_argument("--transition", choices=("gp", "mlp", "lstm"), default="mlp")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--epochs", type=COUNT0, default=0,
                   help="cap the epochs of every network (0: defaults)")
    p.add_argument("--split-fractions", type=_fractions, default=None, metavar="T,C,V,X",
                   help="shares of the train, critic, validation and test roles, summing to 1 "
                        "(default 0.55,0.10,0.15,0.20)")
    p.add_argument("--members", type=COUNT0, default=0, metavar="M",
                   help="networks averaged in an MLP/LSTM Γ (0: the backend's default, 3); "
                        "1 is faster to train and to run batched, slightly less accurate")
    angles = p.add_mutually_exclusive_group()
    angles.add_argument("--relative-angles", dest="relative_angles", action="store_const",
                        const=True, default=None,
                        help="MLP/LSTM Γ takes the actuator angles relative to the episode's "
                             "first row (the default for mlp and lstm: removes the angle "
                             "baseline that drifts between sessions)")
    angles.add_argument("--raw-angles", dest="relative_angles", action="store_const",
                        const=False, help="feed Γ the raw actuator angles (the paper's input)")
    p.add_argument("--no-calibrate", dest="calibrate", action="store_false",
                   help="skip fitting the estimators' calibration on the validation role "
                        "(the estimators then warn and use uncalibrated defaults)")
    p.add_argument("--crossfit-pooling", default="episodes", metavar="episodes|pooled",
                   help=CROSSFIT_POOLING_HELP)
    p.add_argument("--stream-gamma", action=argparse.BooleanOptionalAction, default=True,
                   help="also fit the stateful Γ (an LSTM over whole episodes) that reach "
                        "uses by default (--gamma auto); --no-stream-gamma skips it")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--skip-bad", action="store_true", help=SKIP_BAD_HELP)
    p.set_defaults(func=_train)

    p = sub.add_parser("calibrate", help="re-fit the estimators' calibration on labelled "
                                         "episodes (no retraining); writes a copy")
    _set_copy_args(p, base="model set", episodes="the new session, object or simulator",
                   out="the calibrated copy")
    p.add_argument("--role", default=None, metavar="ROLE",
                   help="use only the episodes of this role of the set's own split (e.g. "
                        "validation: refresh the calibration of a trained set exactly as train "
                        "fits it, without touching its test episodes)")
    p.add_argument("--crossfit-pooling", default="episodes", metavar="episodes|pooled",
                   help=CROSSFIT_POOLING_HELP)
    _report_args(p, estimators="pf,fixed-lag,smoother", scored="before and after")
    p.set_defaults(func=_calibrate)

    p = sub.add_parser("adapt", help="fine-tune a model set on a few labelled episodes of a new "
                                     "session or object, then calibrate; writes a copy")
    _set_copy_args(p, base="base model set", episodes="the new session or object (at least 2)",
                   out="the adapted set")
    p.add_argument("--episodes-max", type=COUNT0, default=0, metavar="N",
                   help="use at most N of the episodes (0: all)")
    p.add_argument("--report", nargs="+", default=(), metavar="PATH",
                   help="labelled episodes to score before/after on (those given to adapt "
                        "are left out)")
    p.add_argument("--features", type=FEATURE_SET, default=None, metavar="N",
                   help="the feature set expected (an error if the base uses another)")
    p.add_argument("--base-data", nargs="+", default=(), metavar="PATH", dest="base_data",
                   help="where the base's validation and test episodes are (by content hash), "
                        "when the data paths in its manifest cannot be read; they calibrate "
                        "beside the held-out episodes")
    _report_args(p, estimators="observation,smoother", scored="in the report")
    p.set_defaults(func=_adapt)

    p = _models_and_data(sub.add_parser("estimate", help="estimate poses of episodes"))
    p.add_argument("--estimator", default="observation",
                   help="observation|ukf|pf|smoother|fixed-lag")
    p.add_argument("--out", required=True, metavar="FILE.npz")
    p.add_argument("--skip-bad", action="store_true", help=SKIP_BAD_HELP)
    add_rerun_args(p)
    add_parallel_arguments(p)
    p.set_defaults(func=_estimate)

    p = _models_and_data(sub.add_parser("evaluate",
                                        help="evaluate estimators against the true pose"))
    p.add_argument("--estimators", type=name_list, default="observation",
                   help="comma-separated list (observation,ukf,pf,smoother,fixed-lag)")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--plots", default=None, metavar="DIR",
                   help="write per-episode figures: path with 95%% ellipses, error and ±2σ")
    p.add_argument("--plot-every", type=COUNT1, default=25, metavar="N",
                   help="a 95%% ellipse every N steps in the path plots (default 25)")
    p.add_argument("--plot-episodes", type=COUNT0, default=6, metavar="N",
                   help="plot the first N episodes per estimator (0: every episode; default 6)")
    p.add_argument("--skip-bad", action="store_true", help=SKIP_BAD_HELP)
    add_rerun_args(p)
    add_parallel_arguments(p)
    p.set_defaults(func=_evaluate)


def _set_copy_args(p: argparse.ArgumentParser, *, base: str, episodes: str, out: str) -> None:
    """The arguments of the commands that write a changed copy of a model set (calibrate, adapt)."""
    p.add_argument("--models", required=True, metavar="DIR", help=f"{base} (not modified)")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH",
                   help=f"labelled episodes of {episodes}")
    p.add_argument("--out", required=True, metavar="DIR2", help=out)


def _check_copy_outputs(a: argparse.Namespace, *, inputs: list[str]) -> None:
    """Check ``--out`` and ``--json`` of calibrate / adapt together, before any work.

    The report is written by the command line after the library call, so the library's own
    check of ``--out`` cannot see it: a ``--json`` inside the input set, over an input or
    inside the new set (whose save replaces the whole folder) is refused here.

    Raises:
        OutputPathError: either output is bad, they name the same place, or ``--json`` lies
            inside ``--out``.
    """
    from hapticpose.data import check_outputs

    check_outputs([("--out", a.out, "modelset"), ("--json", a.json, "file")], inputs=inputs,
                  models=[a.models])


def _report_args(p: argparse.ArgumentParser, *, estimators: str, scored: str) -> None:
    """The estimators a before/after report scores, its seed and its JSON file."""
    p.add_argument("--estimators", type=name_list, default=estimators,
                   help=f"estimators scored {scored} (comma-separated)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--json", default=None, metavar="FILE")


def _models_and_data(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments `estimate` and `evaluate` share: model set, episodes, glance, seed."""
    p.add_argument("--models", required=True, metavar="DIR")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH")
    p.add_argument("--glance", action="store_true", help="give the true pose of row 0")
    p.add_argument("--align-session", action="store_true", dest="align_session",
                   help="the episodes are one new recording session of the set's object: "
                        "shift their FlX readings onto the set's training baseline first "
                        "(features only; not for another object)")
    p.add_argument("--seed", type=SEED, default=0)
    return p


def _fractions(text: str) -> tuple[float, ...]:
    """``T,C,V,X`` → four floats (argparse reports the one-line error)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 4 comma-separated numbers, got {text!r}"
                                         ) from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected 4 comma-separated numbers (train, critic, "
                                         f"validation, test), got {len(values)}")
    return values


def _train(a: argparse.Namespace) -> int:
    from hapticpose.estimation.training import TrainConfig, train

    cfg = TrainConfig(data=a.data, out=a.out, object=a.object, features=a.features,
                      observation=a.observation, transition=a.transition, seed=a.seed,
                      epochs=a.epochs, members=a.members, split_fractions=a.split_fractions,
                      relative_angles=a.relative_angles, calibrate=a.calibrate,
                      crossfit_pooling=a.crossfit_pooling, stream_gamma=a.stream_gamma)
    cfg.skip_bad = a.skip_bad
    _, report = train(cfg)
    val = report["validation_observation"]
    err = stderr_console()
    _print_skipped_report(report.get("skipped", []))
    err.print(f"trained in {report['timings']['total_s']:.1f} s → {a.out}", highlight=False)
    err.print(f"split {report['split']['episodes']}; validation (observation only): "
              f"{val['position_rmse_mm']:.2f} mm, {val['orientation_rmse_deg']:.2f}°, "
              f"NEES {val['nees']:.2f}, coverage95 {val['coverage95']:.3f}; "
              f"motion prior kept: {report['motion']['kept']}", highlight=False)
    if "calibration_s" in report["timings"]:
        err.print(f"estimators calibrated on the validation role in "
                  f"{report['timings']['calibration_s']:.1f} s", highlight=False)
        if report.get("start_spread"):
            err.print(start_spread_line(report["start_spread"]), highlight=False)
        if report.get("smoother_lookahead"):
            err.print(lookahead_line(report["smoother_lookahead"]), highlight=False)
        if report.get("theta_floor"):
            err.print(theta_floor_line(report["theta_floor"]), highlight=False)
        if report.get("start_prior"):
            err.print(start_prior_line(report["start_prior"]), highlight=False)
    stream = report.get("validation_stream_observation")
    if stream:
        err.print(f"stream Γ (validation): {stream['position_rmse_mm']:.2f} mm, "
                  f"{stream['orientation_rmse_deg']:.2f}° in "
                  f"{report['timings']['stream_observation_s']:.1f} s", highlight=False)
    return 0


def start_spread_line(summary: dict) -> str:
    """One line: the start-spread factors (`calibration.start_spread_summary`)."""
    kinds = "; ".join(f"{kind} " + " / ".join(f"{v:.2f}" for v in f)
                      for kind, f in summary["factors"].items())
    return (f"covariance carried to the starts of {summary['population']} labelled episodes "
            f"(x / y / θ factors: {kinds})")


def lookahead_line(summary: dict) -> str:
    """One line: the smoother's look-ahead (`calibration.lookahead_summary`)."""
    if summary.get("skipped"):
        return f"smoother look-ahead: the whole episode ({summary['skipped']}: not judged)"
    if summary.get("steps") is None:
        return "smoother look-ahead: the whole episode (no shorter horizon beat it)"
    return (f"smoother look-ahead: {summary['steps']} steps ({summary['seconds']:.1f} s): each "
            f"row from the rows up to that long after it")


def start_prior_line(summary: dict) -> str:
    """One line: the start prior (`calibration.start_prior_summary`)."""
    if summary.get("skipped"):
        return f"start prior: none ({summary['skipped']})"
    how = ("the labelled starts' spread alone" if summary["ridge"] is None
           else f"ridge {summary['ridge']:g} on the mean of the first {summary['rows']} rows")
    x, y, th = summary["sigma"]
    axes = [n for n, kept in zip(("x", "y", "θ"), summary.get("axes", [True] * 3), strict=True)
            if kept]
    return (f"start prior on {' / '.join(axes)}: {how}, fitted on {summary['episodes']} labelled "
            f"episodes; held-out σ {x:.2f} / {y:.2f} mm, {math.degrees(th):.2f}°")


def theta_floor_line(summary: dict) -> str:
    """One line: whether θ's variance is floored at Γ's own θ spread.

    ``summary``: what `calibration.theta_floor_summary` returns.
    """
    gain, se = summary.get("gain_per_theta_step"), summary.get("se_per_theta_step")
    judged = "" if gain is None else (
        f" (log-likelihood {gain:+.3f}" + ("" if se is None else f" ± {se:.3f}")
        + " per θ step with it)")
    return ("θ variance floored at Γ's own θ spread: "
            + ("kept" if summary["kept"] else "not kept") + judged)


def _calibrate(a: argparse.Namespace) -> int:
    from rich.table import Table

    from hapticpose.estimation.calibration import RecalibrateConfig, recalibrate
    from hapticpose.estimation.calibration_scale import CROSSFIT_MIN_EPISODES

    names = a.estimators
    _check_copy_outputs(a, inputs=a.data)
    res = recalibrate(RecalibrateConfig(models=a.models, data=a.data, out=a.out,
                                        estimators=names, seed=a.seed, role=a.role,
                                        crossfit_pooling=a.crossfit_pooling))
    t = Table(title=f"calibration on {res['episodes']} episodes, {res['rows']} rows "
                    f"({res['calibration_s']:.1f} s) → {res['out']}")
    for col in ("estimator", "RMSE mm before", "after", "coverage95 before", "after",
                "NEES before", "after"):
        t.add_column(col, justify="left" if col == "estimator" else "right")
    for name in names:
        b, f = res["before"][name], res["after"][name]
        t.add_row(name, f"{b['position_rmse_mm']:.2f}", f"{f['position_rmse_mm']:.2f}",
                  f"{b['coverage95']:.3f}", f"{f['coverage95']:.3f}", f"{b['nees']:.2f}",
                  f"{f['nees']:.2f}")
    stdout_console().print(t)
    if res["start_spread"]:
        stderr_console().print(start_spread_line(res["start_spread"]), highlight=False)
    if res["smoother_lookahead"]:
        stderr_console().print(lookahead_line(res["smoother_lookahead"]), highlight=False)
    if res.get("theta_floor"):
        stderr_console().print(theta_floor_line(res["theta_floor"]), highlight=False)
    if res.get("start_prior"):
        stderr_console().print(start_prior_line(res["start_prior"]), highlight=False)
    if not res["crossfit"]:
        stderr_console().print(f"note: {res['episodes']} episodes are too few for the "
                               f"episode-wise cross-fit (it needs {CROSSFIT_MIN_EPISODES}): "
                               f"the covariance is likely overconfident on other episodes")
    if a.json:
        write_json(res, a.json)
    return 0


def _adapt(a: argparse.Namespace) -> int:
    from rich.table import Table

    from hapticpose.estimation.adapt import AdaptCommandConfig, adapt

    names = a.estimators
    _check_copy_outputs(a, inputs=list(a.data) + list(a.report) + list(a.base_data))
    res = adapt(AdaptCommandConfig(models=a.models, data=a.data, out=a.out,
                                   episodes_max=a.episodes_max, report=a.report,
                                   features=a.features, estimators=names, seed=a.seed,
                                   base_data=a.base_data))
    s = res["adapt"]
    if not s["base_calibration_episodes"]:
        stderr_console().print(
            f"warning: none of {a.models}'s validation or test episodes could be read; the "
            f"calibration used the {s['held_out_episodes']} held-out episode(s) alone, which "
            f"cannot show how much episodes differ (coverage may be far below 0.95): pass "
            f"--base-data PATH", highlight=False)
    stderr_console().print(
        f"adapted on {res['episodes']} episodes ({s['fitted_episodes']} fine-tuned on, "
        f"{s['held_out_episodes']} held out to stop and calibrate, beside "
        f"{s['base_calibration_episodes']} of the base's episodes) in {s['wall_s']:.1f} s "
        f"→ {res['out']}", highlight=False)
    if res["report"] is not None:
        r = res["report"]
        t = Table(title=f"report on {r['episodes']} episodes, {r['rows']} rows adapt was not "
                        f"given")
        for col in ("estimator", "RMSE mm before", "after", "coverage95 before", "after"):
            t.add_column(col, justify="left" if col == "estimator" else "right")
        for name in names:
            b, f = r["before"][name], r["after"][name]
            t.add_row(name, f"{b['position_rmse_mm']:.2f}", f"{f['position_rmse_mm']:.2f}",
                      f"{b['coverage95']:.3f}", f"{f['coverage95']:.3f}")
        stdout_console().print(t)
    if a.json:
        write_json(res, a.json)
    return 0


def _estimate(a: argparse.Namespace) -> int:
    start_workers(a, ["hapticpose.estimation.evaluation"], estimators=[a.estimator])
    from hapticpose.estimation.evaluation import EstimateConfig, estimate

    view = open_view(a, "estimate")
    tap = ParticleTap() if view is not None else None
    info = estimate(EstimateConfig(models=a.models, data=a.data, estimator=a.estimator,
                                   glance=a.glance, seed=a.seed, out=a.out,
                                   skip_bad=a.skip_bad, align_session=a.align_session,
                                   observe=tap.attach if tap else None,
                                   parallel=parallel_config(a)))
    _print_skipped(info)
    print_session_offset(info)
    if view is not None:
        with view:
            log_estimate_file(view, a.out, tap, a.estimator)
    stderr_console().print(f"{info['episodes']} episodes, {info['rows']} rows → {info['out']}",
                           highlight=False)
    return 1 if info.get("skipped_episodes") else 0


def _print_skipped(report: dict) -> None:
    """The bad files and the failed episodes a report lists, one line each on stderr."""
    _print_skipped_report(report.get("skipped", []))
    for s in report.get("skipped_episodes", []):
        stderr_console().print(f"skipped {task_error_line(s['episode'], s['error'])}",
                               highlight=False, markup=False, soft_wrap=True)


def _print_skipped_report(skipped: list[dict]) -> None:
    err = stderr_console()
    for s in skipped:
        err.print(f"[yellow]skipped bad file:[/yellow] {s['file']}: {s['reason']}",
                  highlight=False, soft_wrap=True)
    if skipped:
        err.print(f"{len(skipped)} bad file{'s' if len(skipped) > 1 else ''} skipped",
                  highlight=False)


def _evaluate(a: argparse.Namespace) -> int:
    names = a.estimators
    start_workers(a, ["hapticpose.estimation.evaluation"], estimators=names)
    from hapticpose.estimation.evaluation import EvaluateConfig, evaluate

    view = open_view(a, "evaluate")
    tap = ParticleTap() if view is not None else None
    res = evaluate(EvaluateConfig(models=a.models, data=a.data, estimators=names,
                                  glance=a.glance, seed=a.seed, json=a.json, plots=a.plots,
                                  plot_every=a.plot_every, max_plots=a.plot_episodes,
                                  skip_bad=a.skip_bad, align_session=a.align_session,
                                  observe=tap.attach if tap else None,
                                  on_result=trajectory_logger(view, tap) if view else None,
                                  parallel=parallel_config(a)))
    _print_skipped(res)
    print_session_offset(res)
    if view is not None:
        view.close()
    print_evaluation_table(res)
    if a.json == "-":  # a file was written by evaluate itself, before the plots
        write_json(res, a.json)
    return 1 if res.get("skipped_episodes") else 0


def print_evaluation_table(res: dict) -> None:
    """Print an `evaluate` result (docs/formats.md JSON) as one row per estimator."""
    from rich.table import Table

    t = Table(title=f"feature set {res['features']}, {res['episodes']} episodes, {res['rows']} "
                    f"rows ({res.get('excluded', 0)} training episodes excluded)"
                    + (", with glance" if res.get("glance") else ""))
    for col in ("estimator", "pos RMSE mm", "per-axis mm", "within ep mm", "θ RMSE °", "NEES",
                "cov95",
                "cov95 pos", "cov95 θ", "loglik", "loglik modes", "σ rank ρ", "σ top/bottom",
                "ms/step"):
        t.add_column(col, justify="left" if col == "estimator" else "right")
    for name, m in res["results"].items():
        t.add_row(name, f"{m['position_rmse_mm']:.2f}", f"{m['position_rmse_per_axis_mm']:.2f}",
                  f"{m.get('within_episode_rmse_mm', float('nan')):.2f}",
                  f"{m['orientation_rmse_deg']:.2f}", f"{m['nees']:.2f}",
                  f"{m['coverage95']:.3f}", f"{m['coverage95_position']:.3f}",
                  f"{m['coverage95_orientation']:.3f}", f"{m['loglik']:.2f}",
                  f"{m['loglik_modes']:.2f}" if "loglik_modes" in m else "—",
                  f"{m['sigma_spearman']:.2f}", f"{m['sigma_ratio_top_bottom_fifth']:.2f}",
                  f"{m['ms_per_step']:.3f}")
    stdout_console().print(t)
    print_largest_shares(res)
    print_paired_differences(res)


def print_paired_differences(res: dict) -> None:
    """Each estimator's position RMSE against the most accurate one's, paired over episodes."""
    paired = res.get("paired")
    if not paired or not paired["estimators"]:
        return
    out = stdout_console()
    n = paired["episodes"]
    out.print(f"position RMSE against the most accurate ({paired['reference']}), paired over the "
              f"{n} episodes (bootstrap sd and 90 % interval over {paired['resamples']} draws "
              "of them):", highlight=False, soft_wrap=True)
    width = max(len(name) for name in paired["estimators"])
    for name, d in paired["estimators"].items():
        lo, hi = d["interval90_mm"]
        out.print(f"  {name:<{width}}  {d['position_rmse_difference_mm']:+.3f} mm (sd "
                  f"{d['bootstrap_sd_mm']:.3f}, [{lo:+.3f}, {hi:+.3f}]); better on "
                  f"{d['episodes_better']} of {n} episodes", highlight=False, soft_wrap=True)


def print_largest_shares(res: dict) -> None:
    """Per estimator, the episode that carries the largest share of its normalised error."""
    per_episode = res.get("per_episode") or {}
    if res.get("episodes", 0) < 2 or not per_episode:
        return
    out = stdout_console()
    out.print("the episode with the largest share of each estimator's NEES (summed over rows):",
              highlight=False)
    width = max(len(name) for name in per_episode)
    for name, episodes in per_episode.items():
        top = max(episodes, key=lambda e: e["nees_share"])
        out.print(f"  {name:<{width}}  {100 * top['nees_share']:4.1f} % of it in "
                  f"{100 * top['rows_share']:.1f} % of the rows: {top['episode']} (position "
                  f"{top['position_rmse_mm']:.2f} mm, θ {top['orientation_rmse_deg']:.1f}°, "
                  f"NEES {top['nees']:.1f}, cov95 {top['coverage95']:.2f})",
                  highlight=False, soft_wrap=True)
