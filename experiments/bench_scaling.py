"""Benchmark: how EKF-SLAM's cost scales with the landmark capacity and the number of runs,
against the memory roofline measured in the same process.

    python experiments/bench_scaling.py [--data ../shared/data/bailey_webmap]
        [--capacity 35 100 300 1000] [--runs 1 100] [--epochs 200] [--out DIR]

For each capacity ``N`` (state size ``n = 3 + 2N``) and number of runs, a vmapped
`run_filter` over the first ``--epochs`` epochs of the reference map (nearest-neighbour
association) is compiled, then timed. Reported per configuration: run-epochs per second, the
compile time, XLA's memory analysis of the compiled call (arguments + outputs + temporaries:
its peak working set), and the fraction of the memory roofline reached. The roofline model: an
epoch's batch update reads and writes the covariance once (``16 n^2`` bytes in float64; the
prediction, gating and augmentation touch O(n) of it), so ``16 n^2 x run-epochs/s`` is the
covariance traffic achieved; the reference is the bandwidth of a fused elementwise pass
(``P * a + b``, read and write) over an array of the same shape, measured in the same run.
Writes ``bench_scaling.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
# One CPU device per core this process may use (as the CLI does): studies shard runs over them.
CORES = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count())
jax.config.update("jax_num_cpu_devices", len(CORES))

import jaxslam as js  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--capacity", type=int, nargs="+", default=[35, 100, 300, 1000])
    p.add_argument("--runs", type=int, nargs="+", default=[1, 100])
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--out", default="results/bench")
    args = p.parse_args(argv)
    scn = js.data.load_webmap(args.data, loops=1)
    rows = []
    print(f"device: {jax.devices()[0].platform}, cores: {os.cpu_count()}, float64")
    print(
        f"{'capacity':>8} {'n':>5} {'runs':>5} {'compile s':>9} {'run-epochs/s':>13} "
        f"{'XLA peak MB':>11} {'cov GB/s':>9} {'pass GB/s':>9} {'roofline':>8}"
    )
    for cap in args.capacity:
        for runs in args.runs:
            r = js.bench.capacity_row(scn, cap, runs, args.epochs)
            rows.append(r)
            peak = "-" if r["xla_peak_bytes"] is None else f"{r['xla_peak_bytes'] / 2**20:.1f}"
            print(
                f"{cap:>8} {r['state_dim']:>5} {runs:>5} {r['compile_seconds']:>9.2f} "
                f"{r['run_epochs_per_second']:>13,.0f} {peak:>11} "
                f"{r['covariance_bytes_per_second'] / 1e9:>9.2f} "
                f"{r['pass_bandwidth_bytes_per_second'] / 1e9:>9.2f} "
                f"{r['roofline_fraction']:>8.0%}",
                flush=True,
            )
    os.makedirs(args.out, exist_ok=True)
    js.io.write_json(
        os.path.join(args.out, "bench_scaling.json"),
        {"device": jax.devices()[0].platform, "rows": rows},
    )


if __name__ == "__main__":
    main()
