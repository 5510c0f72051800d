"""XLA compile options of the package's own compiled programs, in one place."""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

# XLA:CPU hands dots, and multiply-reduce patterns, to YNNPACK library calls. For the small
# matrices of a filter vmapped over runs (runs x 3x3, 2x73, (8, 3, 2) pairs summed into 3x3,
# ...) a call costs more per run than the epoch's pass over the covariance; restricted to
# convolutions (a filter has none), YNNPACK leaves them to XLA's own fused loops, which run
# the forward pass, the gradient and the main job faster at the same compile time
# (`experiments/bench_gradient.py` against its `--xla-defaults`; figures in
# docs/PERFORMANCE_HISTORY.md). The option is experimental in XLA: where this jaxlib lacks it (older,
# or renamed later) `filter_compiler_options` returns no options at all.
_CPU_FILTER_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"
}

# How the package compiles the simulator (`jaxslam.montecarlo`, `jaxslam.tuning`): its cost is
# random-number generation, whose code LLVM spends seconds optimising at XLA's default level
# for no gain; at level 1 it compiles in half the time and gives the same bits in the same
# run time. The filters keep the default level (level 1 does not compile them faster and runs
# them slower).
SIMULATOR_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}

# How `jaxslam.montecarlo` compiles the per-run statistics of a chunk (NEES, ATE, map RMSE,
# ...): a few passes over the chunk's trajectories once per chunk, where the compile is the
# cost (level 0 compiles them in about half the time).
METRICS_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


@functools.cache
def _accepted(platform: str, items: tuple[tuple[str, Any], ...]) -> bool:
    """Whether this XLA compiles a trivial program with these options."""
    x = jax.device_put(jnp.zeros(()), jax.local_devices(backend=platform)[0])
    lowered = jax.jit(lambda x: x + 1).lower(x)
    try:
        lowered.compile(compiler_options=dict(items))
    except Exception:  # jax.errors.JaxRuntimeError: INVALID_ARGUMENT: no such compile option
        return False
    return True


def filter_compiler_options(platform: str | None = None) -> dict[str, Any]:
    """Compile options for a program that runs filters on `platform` (default: JAX's default
    backend): on a CPU, YNNPACK library calls limited to convolutions (see the comment above;
    faster, same results up to rounding); elsewhere, or where this XLA does not know the
    option, none. The package passes them to the programs it compiles itself
    (`jaxslam.montecarlo`, `jaxslam.tuning`, the replay, the benchmarks); pass them to your own
    ``jax.jit(..., compiler_options=...)`` around `run_filter`. Asking initialises JAX's
    backend (not done at import)."""
    platform = jax.default_backend() if platform is None else platform
    if platform != "cpu":
        return {}
    items = tuple(sorted(_CPU_FILTER_OPTIONS.items()))
    return dict(items) if _accepted(platform, items) else {}


def filter_jit(fun):
    """``eqx.filter_jit(fun, compiler_options=filter_compiler_options())``, the options resolved
    at the first call (so that importing the package does not start JAX's backend)."""
    jitted = None

    @functools.wraps(fun)
    def call(*args, **kwargs):
        nonlocal jitted
        if jitted is None:
            jitted = eqx.filter_jit(fun, compiler_options=filter_compiler_options())
        return jitted(*args, **kwargs)

    return call
