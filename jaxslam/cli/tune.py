"""``jaxslam tune``: fit noise (and model) parameters by gradient, on simulated runs or a log."""

from __future__ import annotations

import sys
import time

from .. import _names
from . import _options as o
from ._exit import EXIT_FAILED, EXIT_OK

ORDER = 4
HELP = "fit noise (and model) parameters by gradient, on simulated runs or a log"
DESCRIPTION = (
    "Without LOG: simulate runs of a scenario and fit from a wrong start. With LOG (a log "
    "folder): fit the log's noise sigmas (and, if asked, its calibration) from its own values "
    "on the first part of the log, check the fit on the rest (exit status 1 where the fitted "
    "values are worse there), and write them as OUT/log.json (replay with --config "
    "OUT/log.json)."
)
OUTPUTS = [("out", "dir", "--out")]


def add_arguments(p) -> None:
    p.add_argument("log", nargs="?", help="a log folder to tune on (default: simulate)")
    p.add_argument(
        "--seconds",
        type=o.positive_float,
        help="LOG: fit on the first SECONDS of the log (default: the first half; with "
        "--no-holdout all of it)",
    )
    p.add_argument(
        "--no-holdout",
        dest="holdout",
        action="store_false",
        help="LOG: do not replay the start and the fitted values on the part not fitted",
    )
    p.add_argument(
        "--fit-speed-scale", action="store_true", help="LOG: fit the odometry's speed scale"
    )
    p.add_argument(
        "--fit-speed-bias", action="store_true", help="LOG: fit the odometry's speed offset"
    )
    p.add_argument(
        "--capacity", type=o.positive_int, help="LOG: landmark slots (default: the log's)"
    )
    p.add_argument(
        "--fit-noise",
        default="all",
        choices=["all", "control", "observation"],
        help="LOG: which sigmas to fit (the others are held at the log's values)",
    )
    p.add_argument(
        "--log-config", help="LOG: start from this log.json instead of the log's (continue a fit)"
    )
    o.scenario_args(p)
    p.add_argument("--runs", type=o.positive_int, default=50)
    p.add_argument("--seed", type=o.seed, default=0)
    p.add_argument(
        "--association",
        choices=_names.ASSOCIATIONS,
        help="default: known for simulated runs, nn for a log",
    )
    p.add_argument(
        "--start-factor", type=o.positive_float, default=3.0, help="initial sigmas x this"
    )
    p.add_argument("--fit-steering-bias", action="store_true")
    p.add_argument("--fit-range-bias", action="store_true")
    p.add_argument("--fit-wheelbase", action="store_true")
    p.add_argument("--steering-bias-deg", type=float, default=0.0, help="true bias simulated")
    p.add_argument("--range-bias", type=float, default=0.0, help="true range bias simulated")
    p.add_argument(
        "--loss",
        default="nll",
        help="nll (the likelihood of all observations; no ground truth needed), pose or nees "
        "(simulated runs; with a LOG with ground truth, nees: the position NEES's consistency), "
        "ate (a LOG with ground truth: the aligned trajectory error)",
    )
    p.add_argument(
        "--groundtruth-std",
        type=o.nonneg_float,
        default=0.0,
        help="LOG, --loss nees: the ground truth's own standard deviation (m)",
    )
    p.add_argument("--solver", default="bfgs", choices=_names.SOLVERS)
    p.add_argument(
        "--max-iterations",
        "--max-steps",
        dest="max_steps",
        type=o.positive_int,
        default=100,
        help="solver iterations (--max-steps: the old name; replay's --max-steps is control "
        "steps per scan)",
    )
    p.add_argument("--out", default="tune_out")
    o.compile_cache_args(p)


def run(args) -> int:
    if args.log is not None:
        return _tune_log(args)
    from ..jobs.tune import tune_job

    if args.fit_noise != "all" or args.log_config is not None:
        raise ValueError("--fit-noise and --log-config need a LOG folder")
    if args.seconds is not None or not args.holdout:
        raise ValueError("--seconds and --no-holdout go with a LOG to tune on")
    if args.fit_speed_scale or args.fit_speed_bias:
        raise ValueError("--fit-speed-scale and --fit-speed-bias go with a LOG to tune on")
    if args.groundtruth_std:
        raise ValueError("--groundtruth-std goes with a LOG to tune on (--loss nees)")
    scenario = o.build_scenario(args)
    t0 = time.perf_counter()
    report = tune_job(
        scenario,
        runs=args.runs,
        seed=args.seed,
        out_dir=args.out,
        association=args.association or "known",
        capacity=args.capacity,
        start_factor=args.start_factor,
        fit_steering_bias=args.fit_steering_bias,
        fit_range_bias=args.fit_range_bias,
        fit_wheelbase=args.fit_wheelbase,
        steering_bias_deg=args.steering_bias_deg,
        range_bias=args.range_bias,
        loss=args.loss,
        solver=args.solver,
        max_steps=args.max_steps,
    )
    print(f"tuned in {time.perf_counter() - t0:.1f} s -> {args.out}/tune.json, tune.png")
    for k in ("true", "initial", "fitted"):
        if k in report:
            print(f"  {k:>8}: {report[k]}")
    if not report.get("success", True):
        print(f"jaxslam: the fit did not converge: {report.get('result')}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _tune_log(args) -> int:
    from ..jobs.tune import LOG_LOSSES, tune_log

    if args.scenario or args.landmarks or args.waypoints or args.config or args.loops is not None:
        raise ValueError("scenario options do not apply when tuning on a log")
    if args.loss not in LOG_LOSSES:
        raise ValueError(f"on a log --loss must be one of {', '.join(LOG_LOSSES)}, got {args.loss}")
    if args.fit_wheelbase:
        raise ValueError("--fit-wheelbase applies to simulated runs (a log's model is its own)")
    if args.groundtruth_std and args.loss != "nees":
        raise ValueError("--groundtruth-std goes with --loss nees")
    t0 = time.perf_counter()
    r = tune_log(
        args.log,
        args.out,
        seconds=args.seconds,
        holdout=args.holdout,
        association=args.association or "nn",
        capacity=args.capacity,
        loss=args.loss,
        fit_steering_bias=args.fit_steering_bias,
        fit_speed_scale=args.fit_speed_scale,
        fit_speed_bias=args.fit_speed_bias,
        fit_range_bias=args.fit_range_bias,
        groundtruth_std=args.groundtruth_std,
        fit_noise=args.fit_noise,
        config=args.log_config,
        solver=args.solver,
        max_steps=args.max_steps,
        progress=_print_step,
    )
    print(f"tuned in {time.perf_counter() - t0:.1f} s -> {args.out}/log.json, tune.json")
    for k in ("initial", "fitted"):
        print(f"  {k:>8}: {_values(r[k])}")
    if "standard_error" in r:
        print(f"  std error: {_errors(r['standard_error'], r['initial'])}")
    code = EXIT_OK
    if not r["success"]:
        print(
            f"jaxslam: the fit stopped without converging ({r['result']}) after "
            f"{r['iterations']} iterations: try more --max-iterations, a start nearer the "
            "optimum (--log-config), or fewer tuned values (--fit-noise)",
            file=sys.stderr,
        )
        code = EXIT_FAILED
    else:
        print(f"  the fit converged in {r['iterations']} iterations")
    h = r.get("holdout")
    if h is not None:
        for k in ("initial", "fitted"):
            e = h[k]
            ate = e.get("heldout_ate")
            ate_s = "" if ate is None else f", held-out ATE {ate:.3f} m"
            nis = e["heldout_nis_per_dof"]
            nis_s = "" if nis is None else f", NIS/dof {nis:.3f}"
            print(
                f"  held out (after {h['split_time']:.1f} s), {k}: {e['result']}, "
                f"{e['landmarks']} landmarks{ate_s}{nis_s}"
            )
        if h["verdict"] == "worse":
            has_truth = "heldout_ate" in h["initial"]
            ate = (
                "calibrate against the log's ground truth instead (--loss ate), "
                if has_truth and r["loss"] != "ate"
                else ""
            )
            print(
                "jaxslam: WARNING: the fitted values are WORSE than the start on the part of "
                "the log not fitted: " + "; ".join(h["reasons"]) + ". Do not use "
                f"{args.out}/log.json as it is: {ate}fit on a longer part of the log "
                "(--seconds), fit fewer values (--fit-noise control), or fit the calibration "
                "too (--fit-speed-scale, --fit-steering-bias)",
                file=sys.stderr,
            )
            code = EXIT_FAILED
        else:
            print("  the fitted values are no worse than the start on the held-out part")
    return code


def _values(v) -> str:
    n = v["noise_std"]
    parts = [f"{k} {x:.4g}" for k, x in {**n["control"], **n["observation"]}.items()]
    parts += [f"{k} {x:.4g}" for k, x in v["calibration"].items()]
    return ", ".join(parts)


def _errors(se, values) -> str:
    """The standard errors by name, as `_values` names the values."""
    n = values["noise_std"]
    parts = [f"{k} {x:.3g}" for k, x in zip(n["control"], se.get("control", ()))]
    parts += [f"{k} {x:.3g}" for k, x in zip(n["observation"], se.get("observation", ()))]
    parts += [f"{k} {se[k]:.3g}" for k in values["calibration"] if k in se]
    if not se.get("hessian_positive_definite", True):
        parts.append("(the Hessian is not positive definite: not a minimum)")
    return ", ".join(parts)


def _print_step(step) -> None:
    """One line per solver step: iteration, loss, gradient norm, current values."""
    p = step.params
    c = ", ".join(f"{x:.4g}" for x in p.noise.control_std.tolist())
    ob = ", ".join(f"{x:.4g}" for x in p.noise.obs_std.tolist())
    print(
        f"  iteration {step.step:3d}  loss {step.loss:.6g}  |grad| {step.grad_norm:.3g}  "
        f"control std [{c}]  obs std [{ob}]  ({step.seconds:.1f} s)",
        flush=True,
    )
