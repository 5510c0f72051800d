"""The Monte Carlo main job timed in a process of its own (`fresh_process_compile` starts it):

    python -m jaxslam.bench._probe --runs N --cache DIR [scenario options] [--float32]
                                   [--cpu-devices N]

It sets up JAX as ``jaxslam montecarlo`` does (float64 unless ``--float32``, one CPU device per
``--cpu-devices``, the persistent compilation cache in ``DIR``), runs the CLI's default study
(`jaxslam.montecarlo` of the default EKF-SLAM, nearest-neighbour association, seed 0) on the
scenario the options name (`jaxslam.data.scenario_from_options`) and prints one JSON object:
``{"compile_seconds": ..., "run_seconds": ...}``.
"""

from __future__ import annotations

import argparse
import json
import sys

# The CLI stores programs in its compilation cache from this compile time on (quicker ones are
# recompiled): the same threshold, so both caches hold the same programs.
MIN_CACHED_COMPILE_SECONDS = 0.5


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxslam.bench._probe")
    p.add_argument("--runs", type=int, required=True)
    p.add_argument("--cache", required=True, help="the persistent compilation cache directory")
    p.add_argument("--landmarks")
    p.add_argument("--waypoints")
    p.add_argument("--config")
    p.add_argument("--loops", type=int)
    p.add_argument("--float32", action="store_true")
    p.add_argument("--cpu-devices", type=int)
    args = p.parse_args(argv)

    import jax

    if args.cpu_devices is not None:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", args.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_SECONDS)

    import jax.random as jr

    from ..data import scenario_from_options
    from ..filters import make_filter
    from ..montecarlo import montecarlo

    scenario = scenario_from_options(
        landmarks=args.landmarks, waypoints=args.waypoints, config=args.config, loops=args.loops
    )
    filt = make_filter("ekf", scenario, association="nn")
    res = montecarlo(filt, scenario.noise(), scenario, runs=args.runs, key=jr.key(0))
    json.dump({"compile_seconds": res.compile_seconds, "run_seconds": res.run_seconds}, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
