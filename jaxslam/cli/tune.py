"""``jaxslam tune``: fit noise (and model) parameters by gradient, on simulated runs or a log."""

from __future__ import annotations

import sys
import time

from . import _options as o
from ._exit import EXIT_FAILED, EXIT_OK

ORDER = 4
HELP = "fit noise (and model) parameters by gradient, on simulated runs or a log"
DESCRIPTION = (
    "Without LOG: simulate runs of a scenario and fit from a wrong start. With LOG (a log "
    "folder): fit the log's noise sigmas from its own values on the log and write them as "
    "OUT/log.json (replay with --config OUT/log.json)."
)
OUTPUTS = [("out", "dir", "--out")]


def add_arguments(p) -> None:
    from ..jobs.tune import SOLVERS

    p.add_argument("log", nargs="?", help="a log folder to tune on (default: simulate)")
    p.add_argument(
        "--seconds", type=o.positive_float, help="LOG: fit on the first SECONDS of the log"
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
        choices=["known", "nn"],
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
    p.add_argument("--loss", default="nll", help="nll (innovation likelihood), pose or nees")
    p.add_argument("--solver", default="bfgs", choices=list(SOLVERS))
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
    if args.seconds is not None:
        raise ValueError("--seconds goes with a LOG to tune on")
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
    from ..jobs.tune import tune_log

    if args.landmarks or args.waypoints or args.config or args.loops is not None:
        raise ValueError("scenario options do not apply when tuning on a log")
    if args.loss != "nll" or args.fit_range_bias or args.fit_wheelbase:
        raise ValueError(
            "on a log only --loss nll and --fit-steering-bias are available (no ground truth)"
        )
    t0 = time.perf_counter()
    r = tune_log(
        args.log,
        args.out,
        seconds=args.seconds,
        association=args.association or "nn",
        capacity=args.capacity,
        fit_steering_bias=args.fit_steering_bias,
        fit_noise=args.fit_noise,
        config=args.log_config,
        solver=args.solver,
        max_steps=args.max_steps,
    )
    print(f"tuned in {time.perf_counter() - t0:.1f} s -> {args.out}/log.json, tune.json")
    for k in ("initial", "fitted"):
        print(f"  {k:>8}: {r[k]}")
    print(
        f"  NIS per dof on the fitted segment: {r['nis_per_dof_before']:.3f} -> "
        f"{r['nis_per_dof_after']:.3f}"
    )
    return EXIT_OK if r["success"] else EXIT_FAILED
