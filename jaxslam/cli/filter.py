"""``jaxslam filter``: a SLAM filter over the measurements in an ``.npz``."""

from __future__ import annotations

import sys

from . import _options as o

ORDER = 3
HELP = "run a SLAM filter over measurements in an .npz"
OUTPUTS = [("out", "file", "--out")]


def add_arguments(p) -> None:
    o.scenario_args(p)
    o.filter_args(p)
    p.add_argument("--data", required=True, help="measurements .npz (jaxslam simulate writes one)")
    p.add_argument("--seed", type=o.seed, default=0, help="PRNG seed of particle filters")
    p.add_argument("--out", default="est.npz")
    o.compile_cache_args(p)


def run(args) -> int:
    from .._solution import result_message, result_name
    from ..jobs.simulate import filter_job

    if args.filter == "ekf-ideal":
        raise ValueError(
            "--filter ekf-ideal needs the true course at every control step, "
            "which only a simulated study has: use `jaxslam montecarlo --filter ekf-ideal`"
        )
    scenario = o.build_scenario(args)

    def make(capacity):
        args.capacity = capacity
        return o.build_filter(args, scenario)

    _, info = filter_job(
        args.data,
        args.out,
        make,
        o.filter_noise(args, scenario),
        association=args.association,
        capacity=args.capacity,
        num_landmarks=scenario.num_landmarks,
        seed=args.seed,
    )
    code = info["result"]
    if code != 0:
        print(
            f"jaxslam: warning: filter failed ({result_name(code)}): {result_message(code)}",
            file=sys.stderr,
        )
    print(f"filtered {info['epochs']} epochs, {info['landmarks']} landmarks -> {args.out}")
    return 0 if code == 0 else 1
