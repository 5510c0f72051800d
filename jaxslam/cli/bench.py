"""``jaxslam bench``: Monte Carlo throughput, compile time, capacity scaling, roofline."""

from __future__ import annotations

from . import _options as o

ORDER = 5
HELP = "benchmark: Monte Carlo throughput, compile time, capacity scaling, roofline"
DESCRIPTION = (
    "Timings of this machine, measured side by side in one process (the numpy comparison is "
    "experiments/bench_montecarlo.py). Writes OUT/bench.json."
)
OUTPUTS = [("out", "dir", "--out")]


def add_arguments(p) -> None:
    o.scenario_args(p)
    p.add_argument("--runs", type=o.positive_int, nargs="+", default=[1, 10, 100, 1000])
    p.add_argument(
        "--blocks",
        type=o.nonneg_int,
        nargs="+",
        default=[0, 3],
        help="main job with each number of EKF leading blocks (default 0 3, side by side)",
    )
    p.add_argument("--capacity", type=o.positive_int, nargs="+", default=[35, 100, 300, 1000])
    p.add_argument("--capacity-runs", type=o.positive_int, nargs="+", default=[1, 100])
    p.add_argument("--epochs", type=o.positive_int, default=50, help="epochs of the capacity study")
    p.add_argument(
        "--gradient-runs",
        type=o.nonneg_int,
        default=10,
        help="runs of the gradient-vs-forward row (jaxslam.bench.gradient_cost; 0 skips it)",
    )
    p.add_argument(
        "--gradient-modes",
        nargs="+",
        default=["reverse, remat", "reverse, nested remat"],
        help="how the gradient row differentiates: any of jaxslam.bench.GRADIENT_MODES ('reverse, "
        "remat', 'reverse, remat, autodiff', 'reverse, nested remat', 'reverse, no remat', "
        "'reverse, no remat, autodiff')",
    )
    p.add_argument("--float32", action="store_true", help="compute in float32")
    p.add_argument(
        "--dynamax",
        action="store_true",
        help="also time dynamax's extended_kalman_filter on the same runs (pip install "
        "'jaxslam[bench]')",
    )
    p.add_argument(
        "--no-fresh-process",
        action="store_true",
        help="skip timing the main job's compile in two new processes (empty, then warm "
        "persistent compilation cache)",
    )
    p.add_argument("--out", default="bench_out")
    o.cpu_devices_args(p)


def run(args) -> int:
    from .. import bench
    from ..jobs.bench import bench_job

    unknown = sorted(set(args.gradient_modes) - set(bench.GRADIENT_MODES))
    if unknown:
        raise ValueError(
            f"unknown --gradient-modes {unknown}; choose from {list(bench.GRADIENT_MODES)}"
        )
    bench_job(
        args.out,
        o.build_scenario(args),
        runs=args.runs,
        blocks=args.blocks,
        capacity=args.capacity,
        capacity_runs=args.capacity_runs,
        epochs=args.epochs,
        gradient_runs=args.gradient_runs,
        gradient_modes=args.gradient_modes,
        float32=args.float32,
        dynamax=args.dynamax,
        fresh_process_argv=None if args.no_fresh_process else o.scenario_argv(args),
    )
    return 0
