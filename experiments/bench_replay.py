"""Benchmark: what the full-rate estimates and the evaluation add to a replay.

    python experiments/bench_replay.py [--log LOGDIR] [--seconds S] [--repeats 5] [--out DIR]

Default log: one simulated loop of the embedded scenario (`jaxslam.data.simulation_log`, 1049
scans, 8392 control rows), written to a temporary folder. In one process, side by side (each
compiled once, then the best of `--repeats`, interleaved):

- ``filter``: the compiled `run_filter` over the log's epochs (what ``summary.json`` calls
  ``seconds``);
- ``full rate``: `jaxslam.filters.step_estimates` (compiled) and `Estimates.from_run`: the
  pose and covariance after every control step;
- ``evaluation``: `jaxslam.evaluation.evaluate_log` (ATE, RPE, map error, NEES; where the log
  has ground truth and landmarks);
- ``replay wall``: `jaxslam.jobs.replay.replay_job` without plots, compilation included (JAX's
  caches cleared before each: a first call of the command, less its imports); the full rate's
  and the evaluation's first calls, compilation included, are part of it.

It prints each time and the full rate's cost as a fraction of the filtering time and of the
replay's wall time, and writes ``bench_replay.json`` into `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402
from jaxslam import evaluation as E  # noqa: E402
from jaxslam.data import read_log, simulation_log, write_log  # noqa: E402
from jaxslam.jobs import replay  # noqa: E402


def _best(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--log", help="a log folder (default: a simulated loop)")
    p.add_argument("--seconds", type=float, help="replay only the first SECONDS")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default="bench_out")
    args = p.parse_args(argv)

    tmp = tempfile.mkdtemp(prefix="bench_replay_")
    log_dir = args.log
    if log_dir is None:
        scn = js.scenarios.loop()
        log_dir = os.path.join(tmp, "simlog")
        write_log(log_dir, simulation_log(scn, js.simulate(jr.key(3), scn)))
    log = read_log(log_dir)
    if args.seconds is not None:
        log = log.head(args.seconds)

    log, filt, params, ep, key, pose0, cov0, _ = replay._setup(log, blocks="auto")
    meas = ep.measurements
    kwargs = dict(init_pose=pose0, init_cov=cov0, key=key, throw=False)
    run = js.run_filter.lower(filt, params, meas, **kwargs).compile(
        compiler_options=js.filter_compiler_options()
    )
    trace = run(filt, params, meas, **kwargs)
    steps = lambda: js.filters.step_estimates(  # noqa: E731
        filt.motion, params, trace.pose, trace.pose_cov, meas, init_pose=pose0, init_cov=cov0
    )

    def full_rate():
        sp, sc = steps()
        return E.Estimates.from_run(ep, trace, sp, sc, pose0, cov0).pose

    est = E.Estimates.from_run(ep, trace, *steps(), pose0, cov0)
    means, _, active, ids = filt.map_estimate(trace.final_state)
    act = np.asarray(active)
    evaluate = lambda: (
        E.evaluate_log(  # noqa: E731
            est, log, map_xy=np.asarray(means)[act], map_ids=np.asarray(ids)[act]
        ).t
    )
    has_truth = log.groundtruth is not None or log.landmarks is not None
    if has_truth:
        evaluate()
    rows = {"filter": [], "full rate": [], "evaluation": [], "replay wall": []}
    for _ in range(args.repeats):  # interleaved
        rows["filter"].append(_best(lambda: run(filt, params, meas, **kwargs).pose, 1))
        rows["full rate"].append(_best(full_rate, 1))
        if has_truth:
            rows["evaluation"].append(_best(evaluate, 1))
    in_replay = []
    for _ in range(min(args.repeats, 3)):
        out = tempfile.mkdtemp(dir=tmp)
        jax.clear_caches()  # compile as a first call would
        t0 = time.perf_counter()
        summary = replay.replay_job(log_dir, out, plots=False, seconds=args.seconds)
        rows["replay wall"].append(time.perf_counter() - t0)
        in_replay.append(summary["estimates_seconds"])
    best = {k: min(v) if v else None for k, v in rows.items()}
    report = {
        "log": os.path.abspath(log_dir),
        "seconds": args.seconds,
        "epochs": int(meas.num_epochs),
        "steps_per_epoch": int(meas.dt.shape[1]),
        "estimate_rows": int(len(est.t)),
        "best_seconds": best,
        "full_rate_in_replay_seconds": min(in_replay),
        "full_rate_over_filter": best["full rate"] / best["filter"],
        "full_rate_over_replay_wall": best["full rate"] / best["replay wall"],
        "full_rate_in_replay_over_replay_wall": min(in_replay) / best["replay wall"],
        "devices": [str(d) for d in jax.devices()],
    }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench_replay.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    print(
        f"log {log_dir} ({report['epochs']} epochs x {report['steps_per_epoch']} steps, "
        f"{report['estimate_rows']} full-rate rows), best of {args.repeats}:"
    )
    for k, v in best.items():
        print(f"  {k:12s} {'-' if v is None else f'{v:.4f} s'}")
    print(f"  full rate inside the replay (compile + run) {min(in_replay):.3f} s")
    print(
        f"  full rate / filter {report['full_rate_over_filter']:.3f}, "
        f"full rate / replay wall {report['full_rate_over_replay_wall']:.4f} "
        f"(inside the replay, compile included: "
        f"{report['full_rate_in_replay_over_replay_wall']:.3f})"
    )


if __name__ == "__main__":
    main()
