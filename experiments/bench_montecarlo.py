"""Benchmark: Monte Carlo EKF-SLAM (reference map, nearest-neighbour association, one loop),
jaxslam against a plain-numpy per-run loop of the same filter, side by side in one process.

    python experiments/bench_montecarlo.py [--data ../shared/data/bailey_webmap] [--runs 1 100 1000]
        [--blocks 0 3]
        [--fastslam --particles 100 1000 --fastslam-runs 1 100 --fastslam-epochs N
         --numpy-epochs 40 --fastslam-only]

Prints run-epochs per second for both and their ratio, and the compile time; writes
``bench_montecarlo.json`` next to the given ``--out``. The numpy loop is timed on a few runs
(its cost per run-epoch does not depend on how many runs there are: it is a loop over runs).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
# One CPU device per core this process may use (as the CLI does): studies shard runs over them.
CORES = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count())
jax.config.update("jax_num_cpu_devices", len(CORES))

import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
import numpy_reference as ref  # noqa: E402


def numpy_rate(scn, runs: int) -> float:
    """Run-epochs per second of the plain numpy per-run loop (same data as jaxslam's runs)."""
    noise = scn.noise()
    Q, R = np.asarray(noise.Q), np.asarray(noise.R)
    keys = jr.split(jr.key(0), runs)
    total, epochs = 0.0, 0
    for i in range(runs):
        d = js.simulate(jr.split(keys[i])[0], scn).measurements
        c, z, v = np.asarray(d.controls), np.asarray(d.z), np.asarray(d.valid)
        t0 = time.perf_counter()
        ref.run_ekf_slam(c, scn.params["dt"], scn.params["wheelbase"], Q, z, v, R)
        total += time.perf_counter() - t0
        epochs += c.shape[0]
    return epochs / total


def numpy_fastslam_rate(scn, particles: int, epochs: int) -> float:
    """Particle-epochs per second of the plain numpy per-particle FastSLAM 1.0 loop."""
    noise = scn.noise()
    d = js.simulate(jr.key(0), scn).measurements
    sl = slice(0, epochs)
    t0 = time.perf_counter()
    ref.run_fastslam1(
        np.asarray(d.controls)[sl],
        scn.params["dt"],
        scn.params["wheelbase"],
        np.asarray(noise.Q),
        np.asarray(d.z)[sl],
        np.asarray(d.valid)[sl],
        np.asarray(d.ids)[sl],
        np.asarray(noise.R),
        particles,
        np.random.default_rng(0),
    )
    return particles * epochs / (time.perf_counter() - t0)


def truncate(scn, epochs: int | None):
    """The scenario's first `epochs` observation epochs (the whole course if None)."""
    if epochs is None or epochs >= scn.num_epochs:
        return scn
    t = epochs * scn.steps_per_epoch
    return js.Scenario(
        landmarks=scn.landmarks,
        waypoints=scn.waypoints,
        course_poses=scn.course_poses[: t + 1],
        course_controls=scn.course_controls[:t],
        params=scn.params,
        num_epochs=int(epochs),
        max_obs=scn.max_obs,
    )


def fastslam_rows(scn, particles_list, runs_list, numpy_epochs, epochs=None):
    rows = []
    scn = truncate(scn, epochs)
    print(
        f"\nFastSLAM (known association, {scn.num_epochs} epochs of the reference loop timed; "
        f"numpy: {numpy_epochs} epochs of one run)"
    )
    print(
        f"{'filter':>10} {'particles':>9} {'runs':>5} {'compile s':>9} {'run s':>8} {'particle-epochs/s':>18} {'numpy':>12} {'x numpy':>8}"
    )
    for particles in particles_list:
        np_rate = numpy_fastslam_rate(scn, particles, numpy_epochs)
        for version in (1, 2):
            f = js.FastSLAM.from_scenario(
                scn, num_particles=particles, version=version, association="known"
            )
            for runs in runs_list:
                res = js.montecarlo(f, scn.noise(), scn, runs=runs, key=jr.key(0))
                rate = particles * runs * res.epochs / res.run_seconds
                rows.append(
                    dict(
                        filter=f"fastslam{version}",
                        particles=particles,
                        runs=runs,
                        epochs=res.epochs,
                        compile_seconds=res.compile_seconds,
                        run_seconds=res.run_seconds,
                        particle_epochs_per_second=rate,
                        numpy_fastslam1_particle_epochs_per_second=np_rate,
                        ratio=rate / np_rate,
                    )
                )
                print(
                    f"{'fastslam' + str(version):>10} {particles:>9} {runs:>5} {res.compile_seconds:>9.1f} {res.run_seconds:>8.2f} {rate:>18,.0f} {np_rate:>12,.0f} {rate / np_rate:>8.1f}",
                    flush=True,
                )
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--runs", type=int, nargs="+", default=[1, 100, 1000])
    p.add_argument("--numpy-runs", type=int, default=3)
    p.add_argument(
        "--blocks",
        type=int,
        nargs="+",
        default=[0, 3],
        help="EKF leading blocks of each jaxslam row (EKFSLAM(blocks=K); default 0 3)",
    )
    p.add_argument("--out", default="bench_out")
    p.add_argument(
        "--fastslam", action="store_true", help="also FastSLAM 1.0/2.0 vs numpy FastSLAM 1.0"
    )
    p.add_argument("--particles", type=int, nargs="+", default=[100, 1000])
    p.add_argument("--fastslam-runs", type=int, nargs="+", default=[1, 100])
    p.add_argument(
        "--numpy-epochs", type=int, default=40, help="epochs timed for the numpy FastSLAM loop"
    )
    p.add_argument(
        "--fastslam-epochs",
        type=int,
        default=None,
        help="time FastSLAM on the first N epochs of the loop only (default: the whole loop)",
    )
    p.add_argument(
        "--fastslam-only", action="store_true", help="skip the EKF-SLAM rows (implies --fastslam)"
    )
    args = p.parse_args(argv)
    scn = js.data.load_webmap(args.data, loops=1)
    capacity = scn.num_landmarks + 5
    print(f"device: {jax.devices()[0].device_kind}, cores: {os.cpu_count()}, float64")
    rows = []
    if args.fastslam_only:
        args.fastslam, args.runs = True, []
    else:
        np_rate = numpy_rate(scn, args.numpy_runs)
        print(f"numpy per-run loop: {np_rate:,.0f} run-epochs/s ({args.numpy_runs} runs timed)")
        print(
            f"{'runs':>6} {'blocks':>6} {'compile s':>10} {'run s':>8} "
            f"{'jaxslam run-epochs/s':>22} {'x numpy':>8}"
        )
    for blocks in [] if args.fastslam_only else args.blocks:
        ekf = js.EKFSLAM.from_scenario(scn, association="nn", capacity=capacity, blocks=blocks)
        for runs in args.runs:
            res = js.montecarlo(ekf, scn.noise(), scn, runs=runs, key=jr.key(0))
            rate = runs * res.epochs / res.run_seconds
            rows.append(
                dict(
                    runs=runs,
                    capacity=capacity,
                    blocks=list(ekf.blocks),
                    compile_seconds=res.compile_seconds,
                    run_seconds=res.run_seconds,
                    jaxslam_run_epochs_per_second=rate,
                    numpy_run_epochs_per_second=np_rate,
                    ratio=rate / np_rate,
                )
            )
            print(
                f"{runs:>6} {blocks:>6} {res.compile_seconds:>10.2f} {res.run_seconds:>8.2f} "
                f"{rate:>22,.0f} {rate / np_rate:>8.1f}",
                flush=True,
            )
    fs_rows = []
    if args.fastslam:
        fs_rows = fastslam_rows(
            scn, args.particles, args.fastslam_runs, args.numpy_epochs, args.fastslam_epochs
        )
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench_montecarlo.json"), "w") as f:
        json.dump({"epochs": scn.num_epochs, "ekf": rows, "fastslam": fs_rows}, f, indent=2)


if __name__ == "__main__":
    main()
