"""``jaxslam montecarlo``: the main job, a Monte Carlo consistency study."""

from __future__ import annotations

import math
import os
import sys

from . import _options as o
from ._exit import EXIT_FAILED, EXIT_OK

ORDER = 1
HELP = "Monte Carlo consistency study (the main job)"
OUTPUTS = [("out", "dir", "--out"), ("checkpoint", "dir", "--checkpoint")]


def add_arguments(p) -> None:
    o.scenario_args(p)
    t = p.add_argument_group(
        "twin of a real log (instead of a scenario: replicas of the log's run, filtered as "
        "`jaxslam replay` filters the log)"
    )
    t.add_argument(
        "--from-log",
        metavar="LOG",
        help="a log folder: the course from its controls, the map from its landmarks.csv "
        "(else from a replay), its sensor and scan times, the noise of its log.json",
    )
    t.add_argument(
        "--log-config",
        metavar="JSON",
        help="with --from-log: a log.json to use instead of the log's own (e.g. a tuned one)",
    )
    o.filter_args(p)
    p.add_argument("--runs", type=o.positive_int, default=100)
    p.add_argument("--seed", type=o.seed, default=0)
    p.add_argument(
        "--chunk-size", type=o.positive_int, help="runs per compiled chunk (memory bound)"
    )
    p.add_argument("--out", default="out", help="output folder (default ./out)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="folder for finished chunks, each written atomically (default OUT/chunks)",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue an interrupted study from its chunks"
    )
    p.add_argument(
        "--max-failed",
        type=o.float_in(0.0, 1.0, what="a fraction in [0, 1]"),
        default=0.1,
        metavar="FRACTION",
        help="exit with code 1 when more than this fraction of the runs failed (default 0.1)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete the chunks of another or unfinished study in the checkpoint folder and "
        "start afresh (without it such a folder is refused)",
    )
    d = p.add_argument_group(
        "multi-host (jax.distributed; or set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID; on SLURM/TPU pods plain --distributed auto-detects)"
    )
    d.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize()")
    d.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    d.add_argument("--num-processes", type=o.positive_int)
    d.add_argument("--process-id", type=o.nonneg_int)
    o.cpu_devices_args(p)
    o.compile_cache_args(p)


def _describe(args, filt) -> dict:
    """The settings summary.json records before the results."""
    fastslam = args.filter.startswith("fastslam")
    return {
        "filter": args.filter,
        **(
            {
                "particles": args.particles,
                "resample": args.resample,
                "resample_threshold": args.resample_threshold,
            }
            if fastslam
            else {}
        ),
        **({"iterations": filt.iterations} if args.filter == "iekf" else {}),
        "association": args.association,
        "update": args.update,
        "heading_sensor": args.heading_sensor,
        "inflate_noise": args.inflate_noise,
    }


def _twin(args, common):
    """The study on a log's twin (`jaxslam.jobs.twin.twin_job`)."""
    from ..jobs.twin import twin_job

    for name in ("scenario", "landmarks", "waypoints", "config", "loops"):
        if getattr(args, name) is not None:
            raise ValueError(
                f"--{name} and --from-log exclude each other (the log is the scenario)"
            )
    for flag, bad in (
        ("--filter ekf-ideal", args.filter == "ekf-ideal"),
        ("--heading-sensor", args.heading_sensor),
        ("--inflate-noise", args.inflate_noise),
        ("--iterations", getattr(args, "iterations", None) is not None),
    ):
        if bad:
            raise ValueError(f"{flag} does not go with --from-log (a log replays as `replay`)")
    s, _ = twin_job(
        args.out,
        args.from_log,
        config=args.log_config,
        filter=args.filter,
        association=args.association,
        capacity=args.capacity,
        update=args.update,
        num_particles=args.particles,
        blocks=args.blocks,
        **common,
    )
    return s


def run(args) -> int:
    import jax

    from ..jobs.montecarlo import montecarlo_job

    if args.distributed or args.coordinator:
        env = os.environ
        kw = {
            k: v
            for k, v in dict(
                coordinator_address=args.coordinator or env.get("JAX_COORDINATOR_ADDRESS"),
                num_processes=args.num_processes
                if args.num_processes is not None
                else o.env_int("JAX_NUM_PROCESSES"),
                process_id=args.process_id
                if args.process_id is not None
                else o.env_int("JAX_PROCESS_ID"),
            ).items()
            if v is not None
        }
        jax.distributed.initialize(**kw)
    lead = jax.process_index() == 0
    progress = None if (args.quiet or not lead) else o.Progress("montecarlo")
    common = dict(
        runs=args.runs,
        seed=args.seed,
        chunk_size=args.chunk_size,
        checkpoint=args.checkpoint,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=progress,
    )
    if args.from_log is not None:
        s = _twin(args, common)
    else:
        if args.log_config is not None:
            raise ValueError("--log-config goes with --from-log")
        scenario = o.build_scenario(args)
        filt = o.build_filter(args, scenario)
        s, _ = montecarlo_job(
            args.out,
            filt,
            o.filter_noise(args, scenario),
            scenario,
            describe=_describe(args, filt),
            **common,
        )
    if s is None:
        return EXIT_OK

    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    print(
        f"{s['runs']} runs x {s['epochs']} epochs: ANEES(pose) mean {fmt(s['anees_pose'], '.3g')}"
        f", median {fmt(s['anees_pose_median'], '.3f')}, degenerate covariance in "
        f"{fmt(s['nees_degenerate_fraction'] and 100 * s['nees_degenerate_fraction'], '.2g')}% "
        f"of run-epochs (band {s['nees_band'][0]:.3f}..{s['nees_band'][1]:.3f}, "
        f"{fmt(s['fraction_inside_band'] and 100 * s['fraction_inside_band'], '.1f')}% of epochs "
        f"inside), RMSE pos {fmt(s['rmse_position'], '.3f')} m, heading "
        f"{fmt(s['rmse_heading'] and math.degrees(s['rmse_heading']), '.3f')} deg, ATE "
        f"{fmt(s['ate'], '.3f')} m, failed "
        f"{s['failed_runs']}; compile {s['compile_seconds']:.1f} s, run {s['run_seconds']:.1f} s "
        f"on {s['devices']} {jax.devices()[0].platform.upper()} device(s) "
        f"({fmt(s['run_epochs_per_second'], '.0f')} run-epochs/s, {s['resumed_runs']} runs "
        f"resumed). -> {args.out}/"
    )
    if "real_log" in s:
        real = s["real_log"]
        print(
            f"the real log: ATE {fmt(real.get('ate_vs_groundtruth'), '.3f')} m against its ground "
            f"truth, NIS mean {fmt(real['nis_mean'], '.3f')} over {real['updates']} updates, "
            f"{real['landmarks']} landmarks ({real['result']}); the replicas: NIS mean "
            f"{fmt(s['nis_mean'], '.3f')}, {fmt(s['landmarks_mapped_mean'], '.1f')} landmarks"
        )
    failed = s["failed_runs"] / s["runs"]
    if failed > args.max_failed:
        print(
            f"jaxslam: study failed: {s['failed_runs']} of {s['runs']} runs failed "
            f"({', '.join(s['failure_reasons'])}), more than --max-failed {args.max_failed:g}",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return EXIT_OK
