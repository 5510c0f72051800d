"""The cost of a gradient of the innovation NLL against a forward pass: time and XLA memory."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import jax.random as jr
import numpy as np

from .._xla import filter_compiler_options
from ..filters import EKFSLAM, default_checkpoint
from ..sim import Scenario

# `gradient_cost`'s modes: the `checkpoint_every` each differentiates with (a function of K)
# and whether the EKF's hand-written reverse rules run (False: `EKFSLAM(reverse_mode=
# "autodiff")`, JAX's autodiff of its plain kernels, the comparison for the rules).
GRADIENT_MODES = {
    "reverse, remat": (lambda K: _segments(K, 1), True),
    "reverse, remat, autodiff": (lambda K: _segments(K, 1), False),
    "reverse, nested remat": (lambda K: _segments(K, 2), True),
    "reverse, no remat": (lambda K: K, True),
    "reverse, no remat, autodiff": (lambda K: None, False),
}
_GRADIENT_REFERENCES = ("reverse, no remat, autodiff", "reverse, remat, autodiff")


def _segments(K, levels):
    return default_checkpoint(K, levels=levels)


def gradient_cost(
    scenario: Scenario,
    runs: int = 10,
    modes: Sequence[str] = ("reverse, remat", "reverse, nested remat"),
    *,
    association: str = "known",
    repeats: int = 3,
    compiler_options: dict[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """Time and peak memory of one gradient of the innovation NLL (`jaxslam.tuning.
    innovation_nll`, w.r.t. all seven `ModelParams` leaves, ``jax.value_and_grad``) against one
    forward pass of the same study (`runs` simulated runs of `scenario`, EKF-SLAM), for each of
    `modes` (`GRADIENT_MODES`). Each is compiled once (default options:
    `filter_compiler_options`, as `jaxslam.tuning.fit` compiles), then timed best of `repeats`,
    interleaved. Memory: XLA's buffer assignment for the compiled call (arguments + outputs +
    temporaries), the peak the computation itself needs. Every gradient is compared with the
    first autodiff mode present (else the first mode): `reference`, ``max_relative_difference``.

    **Returns:** ``{mode: row}`` with ``"forward"`` first; each row has `compile_seconds`,
    `seconds` (best), `peak_bytes`, `temp_bytes`, `argument_bytes`, `time_ratio` and
    `memory_ratio` (against the forward), `checkpoint_every`.
    """
    import jax.flatten_util

    from .. import tuning as jt

    unknown = sorted(set(modes) - set(GRADIENT_MODES) - {"forward"})
    if unknown:
        raise ValueError(
            f"gradient_cost: unknown modes {unknown}; choose from {list(GRADIENT_MODES)}"
        )
    filt = EKFSLAM.from_scenario(scenario, association=association)
    plain = dataclasses.replace(filt, reverse_mode="autodiff")
    data = jt.simulate_runs(jr.key(seed), scenario, runs, steering_bias=0.01)
    x0, unravel = jax.flatten_util.ravel_pytree(jt.ModelParams.from_filter(filt, scenario.noise()))
    K = scenario.num_epochs
    options = filter_compiler_options() if compiler_options is None else compiler_options

    def nll(f, ce):
        return lambda x, d: jt.innovation_nll(f, unravel(x), d, checkpoint_every=ce)

    c = _segments(K, 1)  # the forward pass of the same call as the default gradient's
    fns = {"forward": (jax.jit(nll(filt, c)), c)}
    for m in (m for m in modes if m != "forward"):
        ce, rules = GRADIENT_MODES[m][0](K), GRADIENT_MODES[m][1]
        fns[m] = (jax.jit(jax.value_and_grad(nll(filt if rules else plain, ce))), ce)
    rows, compiled = {}, {}
    for m, (fn, ce) in fns.items():
        t0 = time.perf_counter()
        compiled[m] = fn.lower(x0, data).compile(compiler_options=options)
        ma = compiled[m].memory_analysis()
        jax.block_until_ready(compiled[m](x0, data))  # warm up
        rows[m] = {
            "checkpoint_every": list(ce) if isinstance(ce, tuple) else ce,
            "compile_seconds": time.perf_counter() - t0,
            "peak_bytes": int(
                ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
            ),
            "temp_bytes": int(ma.temp_size_in_bytes),
            "argument_bytes": int(ma.argument_size_in_bytes),
            "seconds": float("inf"),
        }
    for _ in range(repeats):
        for m, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x0, data))
            rows[m]["seconds"] = min(rows[m]["seconds"], time.perf_counter() - t0)
    base = rows["forward"]
    for r in rows.values():
        r["time_ratio"] = r["seconds"] / base["seconds"]
        r["memory_ratio"] = r["peak_bytes"] / base["peak_bytes"]
    grads = {m: jax.tree.leaves(fn(x0, data)[1]) for m, fn in compiled.items() if m != "forward"}
    if grads:
        ref = next(m for m in (*_GRADIENT_REFERENCES, *grads) if m in grads)
        for m, g in grads.items():
            rows[m]["finite"] = all(bool(np.all(np.isfinite(a))) for a in g)
            if m != ref:
                rows[m]["reference"] = ref
                rows[m]["max_relative_difference"] = max(
                    float(np.max(np.abs(a - b) / np.abs(b))) for a, b in zip(g, grads[ref])
                )
    return rows


def gradient_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    """`gradient_cost`'s rows as the lines of a table (with the gradients' agreement)."""
    lines = [
        f"{'mode':<28} {'compile s':>9} {'run s':>8} {'x':>6} {'XLA peak MiB':>12} {'x':>6} "
        f"{'temp MiB':>8}"
    ]
    for name, r in rows.items():
        lines.append(
            f"{name:<28} {r['compile_seconds']:>9.2f} {r['seconds']:>8.3f} "
            f"{r['time_ratio']:>6.2f} {r['peak_bytes'] / 2**20:>12.1f} {r['memory_ratio']:>6.2f} "
            f"{r['temp_bytes'] / 2**20:>8.1f}"
        )
    for name, r in rows.items():
        if "reference" in r:
            lines.append(
                f"  {name} against {r['reference']}: gradients agree to "
                f"{r['max_relative_difference']:.1e} relative (finite: {r['finite']})"
            )
    return lines
