"""Benchmark: jaxslam's EKF-SLAM against dynamax's generic ``extended_kalman_filter`` on the
same problem (reference map, every landmark in the state from the start, known association),
both ``jit(vmap(...))`` over the same simulated runs, side by side in one process, float64.

    pip install 'jaxslam[bench]'   # dynamax, a benchmark-only extra
    python experiments/bench_dynamax.py [--data ../shared/data/bailey_webmap] [--runs 1 10 100 1000]
        [--epochs N | N1 N2 ...] [--landmark-std 1.0] [--repeat 3] [--out bench_out]

Prints run-epochs per second of both and their ratio at each number of runs and writes
``bench_dynamax.json`` in ``--out``. See `jaxslam.bench.dynamax_rates` for what is timed:
``dynamax`` computes jaxslam's posterior exactly (on the state plus 3 control-noise states),
``same size`` is dynamax on exactly jaxslam's state size with a fixed process noise.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import jaxslam as js  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--runs", type=int, nargs="+", default=[1, 10, 100, 1000])
    p.add_argument(
        "--epochs",
        type=int,
        nargs="+",
        default=None,
        help="epochs timed: one number, or one per --runs entry "
        "(default: about 2,000 run-epochs a row, at least 10)",
    )
    p.add_argument("--landmark-std", type=float, default=1.0, help="landmark prior std (m)")
    p.add_argument("--repeat", type=int, default=3, help="best of this many timed calls")
    p.add_argument("--no-same-size", action="store_true", help="skip the same-size variant")
    p.add_argument("--out", default="bench_out")
    args = p.parse_args(argv)
    epochs = args.epochs[0] if args.epochs and len(args.epochs) == 1 else args.epochs
    scn = js.data.load_webmap(args.data, loops=1)
    device = jax.devices()[0]
    print(
        f"jaxslam {js.__version__} vs dynamax on {device.platform} ({device.device_kind}), "
        f"{os.cpu_count()} CPU cores, float64; reference map: {scn.num_landmarks} landmarks "
        f"(state n = {3 + 2 * scn.num_landmarks}), up to {scn.max_obs} observations an epoch",
        flush=True,
    )
    rows = js.bench.dynamax_rates(
        scn,
        args.runs,
        epochs=epochs,
        landmark_std=args.landmark_std,
        same_size=not args.no_same_size,
        repeat=args.repeat,
    )
    same = not args.no_same_size
    head = f"{'runs':>5} {'epochs':>6} {'jaxslam':>10} {'dynamax':>10} {'x':>6}"
    if same:
        head += f" {'same size':>10} {'x':>6}"
    print("run-epochs per second; x: jaxslam / dynamax")
    print(head)
    for r in rows:
        line = (
            f"{r['runs']:>5} {r['epochs']:>6} {r['jaxslam_run_epochs_per_second']:>10,.0f} "
            f"{r['dynamax_run_epochs_per_second']:>10,.0f} {r['ratio_dynamax']:>6.1f}"
        )
        if same:
            line += (
                f" {r['dynamax_same_size_run_epochs_per_second']:>10,.0f} "
                f"{r['ratio_dynamax_same_size']:>6.1f}"
            )
        print(line)
    print(
        "compile s: "
        + ", ".join(
            f"{r['runs']} runs: jaxslam {r['jaxslam_compile_seconds']:.1f}, "
            f"dynamax {r['dynamax_compile_seconds']:.1f}"
            for r in rows
        )
    )
    out = {
        "jaxslam_version": js.__version__,
        "device": {"platform": device.platform, "kind": device.device_kind},
        "cpu_count": os.cpu_count(),
        "dtype": "float64",
        "data": args.data,
        "landmarks": scn.num_landmarks,
        "landmark_std": args.landmark_std,
        "repeat": args.repeat,
        "rows": rows,
    }
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "bench_dynamax.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=2)
    print(f"-> {path}")


if __name__ == "__main__":
    main()
