"""The benchmark job: the tables of ``jaxslam bench`` (the measurements are `jaxslam.bench`)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from .._io import write_json
from .._version import __version__


def bench_job(
    out: str | os.PathLike,
    scenario,
    *,
    runs: Sequence[int] = (1, 10, 100, 1000),
    blocks: Sequence[int] = (0, 3),
    capacity: Sequence[int] = (35, 100, 300, 1000),
    capacity_runs: Sequence[int] = (1, 100),
    epochs: int = 50,
    gradient_runs: int = 10,
    gradient_modes: Sequence[str] = ("reverse, remat", "reverse, nested remat"),
    float32: bool = False,
    dynamax: bool = False,
    fresh_process_argv: list[str] | None = None,
) -> dict[str, Any]:
    """The ``jaxslam bench`` job: measure, side by side in this process, the Monte Carlo main
    job's throughput for each of `runs` with each number of EKF leading `blocks`; with
    `fresh_process_argv` (the scenario's command-line options) its compile time in two new
    processes (empty, then warm persistent compilation cache); the capacity scaling
    (`jaxslam.bench.capacity_row`, `epochs` epochs); optionally dynamax's EKF on the same
    runs; and the gradient's cost against the forward pass (`gradient_runs` runs, each of
    `gradient_modes`). Prints the tables and writes ``out/bench.json``.

    **Returns:** the ``bench.json`` object."""
    import jax

    from .. import bench

    unknown = sorted(set(gradient_modes) - set(bench.GRADIENT_MODES))
    if unknown:
        raise ValueError(
            f"unknown --gradient-modes {unknown}; choose from {list(bench.GRADIENT_MODES)}"
        )
    # In-process compile times are first compiles: no persistent cache (not even one set
    # through JAX_COMPILATION_CACHE_DIR); `fresh_process_compile` measures the cache.
    jax.config.update("jax_enable_compilation_cache", False)
    device = jax.devices()[0]
    print(
        f"jaxslam {__version__} on {jax.device_count()} {device.platform} device(s) "
        f"({device.device_kind}), {os.cpu_count()} CPU cores, "
        f"{'float32' if float32 else 'float64'}"
    )
    mc = []
    for b in blocks:
        mc += bench.montecarlo_rates(scenario, list(runs), blocks=b)
    print(f"Monte Carlo main job ({scenario.num_epochs} epochs, NN association):")
    print(f"{'runs':>6} {'blocks':>6} {'compile s':>10} {'run s':>8} {'run-epochs/s':>13} {'x':>6}")
    base = {r["runs"]: r["run_epochs_per_second"] for r in mc if not r["blocks"]}
    for r in mc:
        x = r["run_epochs_per_second"] / base[r["runs"]] if r["runs"] in base else float("nan")
        print(
            f"{r['runs']:>6} {len(r['blocks']):>6} {r['compile_seconds']:>10.2f} "
            f"{r['run_seconds']:>8.2f} {r['run_epochs_per_second']:>13,.0f} {x:>6.2f}"
        )
    fresh = None
    if fresh_process_argv is not None:
        argv = list(fresh_process_argv) + (["--float32"] if float32 else [])
        argv += ["--cpu-devices", str(jax.device_count())]
        fresh = bench.fresh_process_compile(min(runs), argv)
        print(
            f"Main job in a new process (jaxslam montecarlo --runs {fresh['runs']}): compile "
            f"{fresh['empty_cache_compile_seconds']:.2f} s with an empty persistent compilation "
            f"cache, {fresh['warm_cache_compile_seconds']:.2f} s with the one it filled"
        )
    rows = []
    print(
        f"Capacity scaling ({epochs} epochs, run_filter; each device filters its runs in "
        "vmapped groups):"
    )
    print(
        f"{'capacity':>8} {'n':>5} {'runs':>5} {'dev':>3} {'group':>5} {'compile s':>9} "
        f"{'run-epochs/s':>13} {'XLA peak MB':>11} {'roofline':>8}"
    )
    for cap in capacity:
        for runs in capacity_runs:
            r = bench.capacity_row(scenario, cap, runs, min(epochs, scenario.num_epochs))
            rows.append(r)
            peak = "-" if r["xla_peak_bytes"] is None else f"{r['xla_peak_bytes'] / 2**20:.1f}"
            print(
                f"{cap:>8} {r['state_dim']:>5} {runs:>5} {r['devices']:>3} {r['group']:>5} "
                f"{r['compile_seconds']:>9.2f} {r['run_epochs_per_second']:>13,.0f} {peak:>11} "
                f"{r['roofline_fraction']:>8.0%}"
            )
    dyn = None
    if dynamax:
        dyn = bench.dynamax_rates(scenario, list(runs))
        print(
            "EKF-SLAM vs dynamax extended_kalman_filter (known association, whole map in the state):"
        )
        print(
            f"{'runs':>6} {'epochs':>6} {'jaxslam':>11} {'dynamax':>11} {'x':>6} "
            f"{'same size':>11} {'x':>6}"
        )
        for r in dyn:
            same = r.get("dynamax_same_size_run_epochs_per_second")
            print(
                f"{r['runs']:>6} {r['epochs']:>6} {r['jaxslam_run_epochs_per_second']:>11,.0f} "
                f"{r['dynamax_run_epochs_per_second']:>11,.0f} {r['ratio_dynamax']:>6.1f} "
                + (f"{same:>11,.0f} {r['ratio_dynamax_same_size']:>6.1f}" if same else "")
            )
    grad = None
    if gradient_runs:
        grad = bench.gradient_cost(scenario, gradient_runs, list(gradient_modes))
        print(
            f"Gradient of the innovation NLL against the forward pass ({gradient_runs} "
            f"runs x {scenario.num_epochs} epochs, known association, seven parameters):"
        )
        print("\n".join(bench.gradient_table(grad)))
    report = {
        "jaxslam_version": __version__,
        "device": {"platform": device.platform, "kind": device.device_kind},
        "devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "dtype": "float32" if float32 else "float64",
        "scenario": scenario.config,
        "montecarlo": mc,
        "main_job_new_process": fresh,
        "capacity_scaling": rows,
        "dynamax": dyn,
        "gradient": grad,
    }
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "bench.json"), report)
    print(f"-> {out}/bench.json")
    return report
