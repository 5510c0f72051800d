"""Benchmarks behind ``jaxslam bench``: throughput, compile time, working set and the memory
roofline of EKF-SLAM, measured side by side in one process (timing lives here and in
``experiments/``, never in tests).

```python
import jax
jax.config.update("jax_enable_x64", True)
from jaxslam import bench, scenarios

rows = bench.montecarlo_rates(scenarios.loop(), runs=[1, 100])
cold_warm = bench.fresh_process_compile(runs=10)  # the main job in two new processes
row = bench.capacity_row(scenarios.loop(), capacity=100, runs=100, epochs=50)
cost = bench.gradient_cost(scenarios.loop(), runs=10)  # gradient vs forward, time and memory
print("\n".join(bench.gradient_table(cost)))
rows = bench.dynamax_rates(scenarios.loop(), runs=[1, 100])  # needs jaxslam[bench]
```

The plain-numpy comparison (a per-run loop of the same filter) needs the repository's
independent numpy reference and is in ``experiments/bench_montecarlo.py``. The comparison
with dynamax's generic EKF (`dynamax_rates`, `KnownMapEKF`) needs the benchmark-only extra
``pip install 'jaxslam[bench]'``; dynamax is imported on first use only.

Modules: ``_throughput`` (`montecarlo_rates`, `capacity_row`, `pass_bandwidth`), ``_compile``
(`fresh_process_compile`, which times ``_probe`` in new processes), ``_gradient``
(`gradient_cost`, `gradient_table`, `GRADIENT_MODES`) and ``_dynamax`` (`KnownMapEKF`,
`dynamax_rates`).
"""

from ._compile import fresh_process_compile as fresh_process_compile
from ._dynamax import KnownMapEKF as KnownMapEKF, dynamax_rates as dynamax_rates
from ._gradient import (
    GRADIENT_MODES as GRADIENT_MODES,
    gradient_cost as gradient_cost,
    gradient_table as gradient_table,
)
from ._throughput import (
    capacity_row as capacity_row,
    montecarlo_rates as montecarlo_rates,
    pass_bandwidth as pass_bandwidth,
)

__all__ = [
    "GRADIENT_MODES",
    "KnownMapEKF",
    "capacity_row",
    "dynamax_rates",
    "fresh_process_compile",
    "gradient_cost",
    "gradient_table",
    "montecarlo_rates",
    "pass_bandwidth",
]
