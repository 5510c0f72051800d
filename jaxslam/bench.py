"""Benchmarks behind ``jaxslam bench``: throughput, compile time, working set and the memory
roofline of EKF-SLAM, measured side by side in one process (timing lives here and in
``experiments/``, never in tests).

```python
import jax
jax.config.update("jax_enable_x64", True)
from jaxslam import bench, scenarios

rows = bench.montecarlo_rates(scenarios.loop(), runs=[1, 100])
row = bench.capacity_row(scenarios.loop(), capacity=100, runs=100, epochs=50)
```

The plain-numpy comparison (a per-run loop of the same filter) needs the repository's
independent numpy reference and is in ``experiments/bench_montecarlo.py``.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import jax.random as jr

from .filters import EKFSLAM, SaveAt, run_filter
from .montecarlo import montecarlo
from .sim import Scenario, simulate

__all__ = ["capacity_row", "montecarlo_rates", "pass_bandwidth"]


def _best_of(fn, *args, repeat: int = 3) -> float:
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def pass_bandwidth(shape, passes: int = 20, dtype=None) -> float:
    """Bytes per second of a fused read-modify-write pass over an array of `shape`
    (`passes` of them in one compiled loop, so call overhead does not count): the reference
    for the roofline fraction."""
    x = jnp.ones(shape, dtype)
    f = jax.jit(lambda a: jax.lax.fori_loop(0, passes, lambda i, b: b * 1.0000001 + 1e-9, a))
    t = _best_of(f, x)
    return passes * 2 * x.size * x.dtype.itemsize / t


def montecarlo_rates(
    scenario: Scenario, runs: list[int], *, association: str = "nn", seed: int = 0
) -> list[dict[str, Any]]:
    """Run-epochs per second of the main job (`jaxslam.montecarlo`: simulation, EKF-SLAM and
    metrics) at each number of runs, with its first-call compile time."""
    filt = EKFSLAM.from_scenario(scenario, association=association)
    out = []
    for r in runs:
        res = montecarlo(filt, scenario.noise(), scenario, runs=r, key=jr.key(seed))
        out.append(
            {
                "runs": r,
                "epochs": scenario.num_epochs,
                "capacity": filt.capacity,
                "compile_seconds": res.compile_seconds,
                "run_seconds": res.run_seconds,
                "run_epochs_per_second": r * scenario.num_epochs / res.run_seconds,
            }
        )
    return out


def capacity_row(scenario: Scenario, capacity: int, runs: int, epochs: int) -> dict[str, Any]:
    """One configuration of the capacity-scaling study: a vmapped `run_filter` (NN
    association) over the first `epochs` epochs of `runs` simulated runs with `capacity`
    landmark slots. Returns the rate, the compile time, XLA's memory analysis of the compiled
    call (arguments + outputs + temporaries) and the roofline fraction: an epoch's batch update
    reads and writes the covariance once (``2 n^2`` elements), against `pass_bandwidth` over an
    array of the same shape."""
    ekf = EKFSLAM.from_scenario(scenario, capacity=capacity, association="nn")
    keys = jr.split(jr.key(0), runs)
    data = jax.vmap(simulate, (0, None))(keys, scenario)
    meas = jax.tree.map(lambda a: a[:, :epochs], data.measurements)
    noise = scenario.noise()

    def run(m):
        tr = run_filter(ekf, noise, m, saveat=SaveAt(pose=True, info=False), throw=False)
        return tr.pose, tr.final_state.active.sum()

    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(run)).lower(meas).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    peak = None
    if mem is not None:
        peak = int(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes)
    t = _best_of(compiled, meas, repeat=2)
    n = 3 + 2 * capacity
    rate = runs * epochs / t
    itemsize = meas.controls.dtype.itemsize
    bw = pass_bandwidth((runs, n, n), dtype=meas.controls.dtype)
    achieved = 2 * itemsize * n * n * rate
    return {
        "capacity": capacity,
        "state_dim": n,
        "runs": runs,
        "epochs": epochs,
        "compile_seconds": compile_s,
        "seconds": t,
        "run_epochs_per_second": rate,
        "xla_peak_bytes": peak,
        "covariance_bytes_per_second": achieved,
        "pass_bandwidth_bytes_per_second": bw,
        "roofline_fraction": achieved / bw,
    }
