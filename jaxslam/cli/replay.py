"""``jaxslam replay``: a log folder replayed with a SLAM filter."""

from __future__ import annotations

from .. import _names
from . import _options as o

ORDER = 7
HELP = "replay a log folder with a SLAM filter"
OUTPUTS = [("out", "dir", "--out")]


def add_arguments(p) -> None:
    p.add_argument("log", help="log folder (log.json, controls.csv, observations.csv, ...)")
    p.add_argument("--filter", default="ekf", choices=o.filter_choices(simulation=False))
    p.add_argument("--association", default="nn", choices=_names.ASSOCIATIONS)
    p.add_argument("--capacity", type=o.positive_int)
    p.add_argument("--particles", type=o.positive_int, default=100)
    p.add_argument("--seed", type=o.seed, default=0)
    p.add_argument("--update", default="batch", choices=_names.UPDATES)
    p.add_argument(
        "--gate-accept", type=o.nonneg_float, help="NIS gate to associate (default: log's, 4)"
    )
    p.add_argument(
        "--gate-new", type=o.nonneg_float, help="NIS gate for a new landmark (log's, 25)"
    )
    p.add_argument(
        "--max-steps", type=o.positive_int, help="control steps per scan (default: the log's)"
    )
    p.add_argument(
        "--min-range", type=o.nonneg_float, help="use only observations at least this far"
    )
    p.add_argument(
        "--max-range", type=o.positive_float, help="use only observations at most this far"
    )
    p.add_argument(
        "--max-dt",
        type=o.positive_float,
        help="the longest control step accepted, in seconds (default: the log's filter.max_dt, "
        "else 60): a longer one is refused as a gap in the log",
    )
    p.add_argument(
        "--seconds", type=o.positive_float, help="replay only the first SECONDS of the log"
    )
    p.add_argument(
        "--blocks",
        type=o.blocks_arg,
        default="auto",
        metavar="auto|K|B1,B2,...",
        help="EKF: grow the state through K evenly spaced leading blocks of slots (or these "
        "sizes) as landmarks are mapped (default auto: one per 64 slots of capacity, at most "
        "7, where the log is long enough to repay the compile; 0: the whole state throughout)",
    )
    p.add_argument("--config", metavar="JSON", help="a log.json replacing the log's own")
    p.add_argument("--no-plots", action="store_true", help="skip map.png and nis.png")
    p.add_argument("--out", default="replay_out")
    o.compile_cache_args(p)


def run(args) -> int:
    from ..jobs.replay import ReplayOptions, replay_job

    options = ReplayOptions(
        filter=args.filter,
        association=args.association,
        capacity=args.capacity,
        gate_accept=args.gate_accept,
        gate_new=args.gate_new,
        update=args.update,
        max_steps=args.max_steps,
        min_range=args.min_range,
        max_range=args.max_range,
        max_dt=args.max_dt,
        num_particles=args.particles,
        seed=args.seed,
        blocks=args.blocks,
    )
    s = replay_job(
        args.log,
        args.out,
        options,
        plots=not args.no_plots,
        config=args.config,
        seconds=args.seconds,
    )
    keys = (
        "seconds",
        "realtime_factor",
        "landmarks",
        "nis_mean",
        "ate_vs_groundtruth",
        "ate_pairs",
        "landmark_rmse",
        "result",
    )
    print(", ".join(f"{k} {s.get(k)}" for k in keys), f"-> {args.out}/")
    return 0 if s.get("result") == "successful" else 1
