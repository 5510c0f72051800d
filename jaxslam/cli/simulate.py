"""``jaxslam simulate``: one simulated run to an ``.npz`` (and a log folder)."""

from __future__ import annotations

from . import _options as o

ORDER = 2
HELP = "simulate one run to an .npz"
OUTPUTS = [("out", "file", "--out"), ("log", "dir", "--log")]


def add_arguments(p) -> None:
    o.scenario_args(p)
    p.add_argument("--float32", action="store_true")
    p.add_argument("--seed", type=o.seed, default=0)
    p.add_argument("--out", default="sim.npz")
    p.add_argument(
        "--log",
        metavar="DIR",
        help="also write the run as a log folder (controls, observations with ids, ground "
        "truth, landmarks: replay it with `jaxslam replay DIR`)",
    )
    o.compile_cache_args(p)


def run(args) -> int:
    from ..jobs.simulate import simulate_job

    scenario = o.build_scenario(args)
    simulate_job(args.out, scenario, seed=args.seed, log=args.log)
    dest = args.out + (f" and the log folder {args.log}" if args.log is not None else "")
    steps = scenario.num_epochs * scenario.steps_per_epoch
    print(f"simulated {scenario.num_epochs} epochs ({steps} steps) -> {dest}")
    return 0
