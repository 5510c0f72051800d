"""Benchmark: the cost of one gradient of the innovation NLL against one forward pass of the same
study (default: 10 simulated runs x one loop of the reference map, EKF-SLAM, float64).

    python experiments/bench_gradient.py [--data ../shared/data/bailey_webmap] [--runs 10]
                                         [--association known] [--repeats 5] [--out DIR]

The gradient is w.r.t. all seven `jaxslam.tuning.ModelParams` leaves (four log-sigmas,
wheelbase, steering bias, range bias). Modes:

- ``forward``: ``innovation_nll`` only (the baseline);
- ``reverse, remat``: ``jax.value_and_grad`` with the default rematerialisation
  (``checkpoint_every = ceil(sqrt(K))``-ish segments, `jaxslam.tuning.default_checkpoint`),
  which runs the EKF's covariance kernels with their hand-written reverse rules
  (`EKFSLAM.reverse_kernels`);
- ``reverse, remat, autodiff``: the same with JAX's autodiff of the plain kernels (the
  comparison for the hand-written rules);
- ``reverse, nested remat``: two levels of segments (``default_checkpoint(K, levels=2)``,
  ``~K^(2/3)`` epochs split in ``~K^(1/3)``): less memory, one more forward pass;
- ``reverse, no remat``: one segment of all ``K`` epochs (``checkpoint_every=K``): the
  hand-written rules, no rematerialisation, every epoch's residuals stored;
- ``reverse, no remat, autodiff``: ``checkpoint_every=None``, JAX's autodiff of the plain
  kernels with every epoch's residuals stored.

The measurement is `jaxslam.bench.gradient_cost` (also a row of ``jaxslam bench``). Time:
compile once, then the best of `--repeats` runs of each, interleaved. Memory: XLA's buffer
assignment for the compiled executable (arguments + outputs + temporaries; the data are
arguments, not constants), i.e. the peak the computation itself needs, not the process RSS.
Compiled with `js.filter_compiler_options()`, as `jaxslam.tuning.fit` compiles (`--xla-defaults`:
without). Every gradient is checked against the first autodiff mode timed. Writes
``bench_gradient.json`` into `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import jaxslam as js  # noqa: E402
from jaxslam.bench import GRADIENT_MODES, gradient_cost, gradient_table  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--loops", type=int, default=1)
    p.add_argument("--association", default="known", choices=["known", "nn"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument(
        "--modes",
        nargs="+",
        default=["forward", *GRADIENT_MODES],
        choices=["forward", *GRADIENT_MODES],
        help='modes to time; "forward" is always included',
    )
    p.add_argument(
        "--xla-defaults",
        action="store_true",
        help="compile with XLA's defaults instead of js.filter_compiler_options() (what the "
        "package's fit compiles with)",
    )
    p.add_argument("--out", default="bench_out")
    args = p.parse_args(argv)

    scn = js.data.load_webmap(args.data, loops=args.loops)
    K = scn.num_epochs
    options = {} if args.xla_defaults else js.filter_compiler_options()
    print(
        f"{jax.devices()[0].device_kind}, {os.cpu_count()} cores, float64: {args.runs} runs x "
        f"{K} epochs, {args.association} association, remat segment "
        f"{js.filters.default_checkpoint(K)} (nested {js.filters.default_checkpoint(K, levels=2)}), compiler "
        f"options {options}"
    )
    rows = gradient_cost(
        scn,
        args.runs,
        args.modes,
        association=args.association,
        repeats=args.repeats,
        compiler_options=options,
    )
    print("\n".join(gradient_table(rows)))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench_gradient.json"), "w", encoding="utf-8") as fh:
        json.dump(
            {
                "runs": args.runs,
                "epochs": K,
                "association": args.association,
                "cores": os.cpu_count(),
                "compiler_options": options,
                "modes": rows,
            },
            fh,
            indent=2,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
