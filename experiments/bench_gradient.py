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

Time: compile once, then the best of `--repeats` runs of each, interleaved. Memory: XLA's buffer
assignment for the compiled executable (arguments + outputs + temporaries; the data are
arguments, not constants), i.e. the peak the computation itself needs, not the process RSS.
Compiled with `js.filter_compiler_options()`, as `jaxslam.tuning.fit` compiles (`--xla-defaults`:
without). Writes ``bench_gradient.json`` into `--out`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.flatten_util  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402
import jaxslam.tuning as jt  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
AUTODIFF = ("reverse, no remat, autodiff", "reverse, remat, autodiff")  # references, in order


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
        default=[
            "forward",
            "reverse, remat",
            "reverse, remat, autodiff",
            "reverse, nested remat",
            "reverse, no remat",
            "reverse, no remat, autodiff",
        ],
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
    filt = js.EKFSLAM.from_scenario(scn, association=args.association)
    data = jt.simulate_runs(jr.key(0), scn, args.runs, steering_bias=0.01)
    params = jt.ModelParams.from_filter(filt, scn.noise())
    x0, unravel = jax.flatten_util.ravel_pytree(params)
    K = scn.num_epochs
    c = jt.default_checkpoint(K)
    nested = jt.default_checkpoint(K, levels=2)
    options = {} if args.xla_defaults else js.filter_compiler_options()
    print(
        f"{jax.devices()[0].device_kind}, {os.cpu_count()} cores, float64: {args.runs} runs x "
        f"{K} epochs, {args.association} association, capacity {filt.capacity} "
        f"(state {3 + 2 * filt.capacity}), remat segment {c} (nested {nested}), compiler options "
        f"{options}"
    )

    def nll(x, d, ce, f=filt):
        return jt.innovation_nll(f, unravel(x), d, checkpoint_every=ce)

    class AutodiffKernels(type(filt)):
        """The filter as run with checkpoint_every, but with its plain kernels."""

        def for_reverse_mode(self):
            return self

    plain = AutodiffKernels(
        **{f.name: getattr(filt, f.name) for f in dataclasses.fields(filt) if f.init}
    )

    modes = {
        "forward": jax.jit(lambda x, d: nll(x, d, "auto")),
        "reverse, remat": jax.jit(jax.value_and_grad(lambda x, d: nll(x, d, "auto"))),
        "reverse, remat, autodiff": jax.jit(
            jax.value_and_grad(lambda x, d: nll(x, d, "auto", plain))
        ),
        "reverse, nested remat": jax.jit(jax.value_and_grad(lambda x, d: nll(x, d, nested))),
        "reverse, no remat": jax.jit(jax.value_and_grad(lambda x, d: nll(x, d, K))),
        "reverse, no remat, autodiff": jax.jit(jax.value_and_grad(lambda x, d: nll(x, d, None))),
    }
    compiled, rows = {}, {}
    wanted = ["forward"] + [m for m in args.modes if m != "forward"]
    unknown = sorted(set(wanted) - set(modes))
    if unknown:
        raise SystemExit(f"unknown modes {unknown}; choose from {sorted(modes)}")
    modes = {k: modes[k] for k in wanted}
    for name, fn in modes.items():
        t0 = time.perf_counter()
        compiled[name] = fn.lower(x0, data).compile(compiler_options=options)
        ma = compiled[name].memory_analysis()
        mem = ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
        rows[name] = {
            "compile_seconds": time.perf_counter() - t0,
            "temp_bytes": int(ma.temp_size_in_bytes),
            "argument_bytes": int(ma.argument_size_in_bytes),
            "peak_bytes": int(mem),
            "seconds": [],
        }
        jax.block_until_ready(compiled[name](x0, data))  # warm up
    for _ in range(args.repeats):
        for name, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x0, data))
            rows[name]["seconds"].append(time.perf_counter() - t0)
    base = rows["forward"]
    print(
        f"{'mode':<28} {'compile s':>9} {'run s':>8} {'x fwd':>6} {'peak MB':>8} {'x fwd':>6} "
        f"{'temp MB':>8}"
    )
    for name, r in rows.items():
        r["best_seconds"] = min(r["seconds"])
        r["time_ratio"] = r["best_seconds"] / min(base["seconds"])
        r["memory_ratio"] = r["peak_bytes"] / base["peak_bytes"]
        print(
            f"{name:<28} {r['compile_seconds']:>9.1f} {r['best_seconds']:>8.3f} "
            f"{r['time_ratio']:>6.2f} {r['peak_bytes'] / 1e6:>8.1f} {r['memory_ratio']:>6.2f} "
            f"{r['temp_bytes'] / 1e6:>8.1f}"
        )
    grads = {k: jax.tree.leaves(fn(x0, data)[1]) for k, fn in compiled.items() if k != "forward"}
    if grads:
        print(
            "gradients finite:",
            all(bool(np.all(np.isfinite(a))) for g in grads.values() for a in g),
        )
        ref = next(k for k in (*AUTODIFF, *grads) if k in grads)
        for k, g in grads.items():
            if k != ref:
                diff = max(float(np.max(np.abs(a - b) / np.abs(b))) for a, b in zip(g, grads[ref]))
                rows[k]["max_relative_difference_to_" + ref.replace(", ", "_")] = diff
                print(f"{k} vs {ref}: max relative difference {diff:.1e}")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench_gradient.json"), "w", encoding="utf-8") as fh:
        json.dump(
            {
                "runs": args.runs,
                "epochs": K,
                "association": args.association,
                "capacity": filt.capacity,
                "checkpoint_every": c,
                "checkpoint_every_nested": list(nested),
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
