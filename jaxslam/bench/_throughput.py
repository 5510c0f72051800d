"""Throughput: the Monte Carlo main job's rate, the capacity-scaling rows and the memory
bandwidth they are held against (the roofline)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from .._xla import filter_compiler_options
from ..filters import EKFSLAM, SaveAt, run_filter
from ..montecarlo import default_chunk_size, montecarlo
from ..sim import Scenario, simulate
from ._timing import _best_of


def _run_sharding(runs: int, devices: Sequence | None) -> jax.sharding.NamedSharding:
    """The leading (run) axis split over the most of `devices` (default: all local devices)
    that divide `runs` evenly (`jaxslam.montecarlo` instead pads a chunk to a multiple of its
    devices)."""
    devices = list(jax.local_devices() if devices is None else devices)
    ndev = max(d for d in range(1, len(devices) + 1) if runs % d == 0)
    mesh = jax.sharding.Mesh(np.asarray(devices[:ndev]), ("runs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))


def pass_bandwidth(
    shape, passes: int = 20, dtype=None, *, devices: Sequence | None = None
) -> float:
    """Bytes per second of a fused read-modify-write pass over an array of `shape`
    (`passes` of them in one compiled loop, so call overhead does not count), its leading axis
    split over `devices` as `capacity_row` splits its runs: the reference for the roofline
    fraction."""
    x = jax.device_put(jnp.ones(shape, dtype), _run_sharding(shape[0], devices))
    f = jax.jit(lambda a: jax.lax.fori_loop(0, passes, lambda i, b: b * 1.0000001 + 1e-9, a))
    t = _best_of(f, x)
    return passes * 2 * x.size * x.dtype.itemsize / t


def montecarlo_rates(
    scenario: Scenario,
    runs: list[int],
    *,
    association: str = "nn",
    seed: int = 0,
    blocks: int | tuple[int, ...] = 0,
) -> list[dict[str, Any]]:
    """Run-epochs per second of the main job (`jaxslam.montecarlo`: simulation, EKF-SLAM and
    metrics) at each number of runs, with its first-call compile time; `blocks`: the EKF's
    leading blocks (`EKFSLAM`)."""
    filt = EKFSLAM.from_scenario(scenario, association=association, blocks=blocks)
    out = []
    for r in runs:
        res = montecarlo(filt, scenario.noise(), scenario, runs=r, key=jr.key(seed))
        out.append(
            {
                "runs": r,
                "epochs": scenario.num_epochs,
                "capacity": filt.capacity,
                "blocks": list(filt.blocks),
                "compile_seconds": res.compile_seconds,
                "run_seconds": res.run_seconds,
                "run_epochs_per_second": r * scenario.num_epochs / res.run_seconds,
            }
        )
    return out


def capacity_row(
    scenario: Scenario,
    capacity: int,
    runs: int,
    epochs: int,
    *,
    devices: Sequence | None = None,
    group: int | None = None,
) -> dict[str, Any]:
    """One configuration of the capacity-scaling study: `run_filter` (NN association) over
    the first `epochs` epochs of `runs` simulated runs with `capacity` landmark slots, in one
    compiled call. The runs are split over `devices` (default: all local devices; as many of
    them as divide `runs`), and each device filters its share in groups of `group` vmapped
    runs one after another (default: the group `jaxslam.montecarlo` gives a device, whose
    covariances stay in cache; ``group=runs`` is one vmapped batch). The rate counts the
    `runs` only, though a device's share is padded to whole groups.

    Returns the rate, the compile time, the runs' mean final pose and number of mapped
    landmarks (which do not depend on the grouping), XLA's memory analysis of the compiled call
    (arguments + outputs + temporaries, of all devices) and the roofline fraction: an epoch's
    batch update reads and writes the covariance once (``2 n^2`` elements), against
    `pass_bandwidth` over an array of the runs' covariances on the same devices."""
    ekf = EKFSLAM.from_scenario(scenario, capacity=capacity, association="nn")
    noise = scenario.noise()
    keys = jr.split(jr.key(0), runs)
    data = jax.vmap(simulate, (0, None))(keys, scenario)
    if group is not None and (int(group) != group or group < 1):
        raise ValueError(f"capacity_row: group must be a positive integer, got {group!r}")
    sharding = _run_sharding(runs, devices)
    ndev = sharding.mesh.size
    share = runs // ndev
    if group is None:
        group = max(1, default_chunk_size(ekf, noise, scenario) // ndev)
    groups = -(-share // min(group, share))
    group = -(-share // groups)  # balanced; a device's share padded with copies of run 0
    pad = ndev * groups * group - runs
    meas = jax.tree.map(lambda a: a[:, :epochs], data.measurements)
    meas = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, 0)]), meas)
    meas = jax.device_put(meas, sharding)

    def run(m):
        tr = run_filter(ekf, noise, m, saveat=SaveAt(pose=True, info=False), throw=False)
        return tr.pose, tr.final_state.active.sum()

    spec = jax.sharding.PartitionSpec("runs")
    fn = jax.shard_map(
        lambda m: jax.lax.map(run, m, batch_size=group),
        mesh=sharding.mesh,
        in_specs=spec,
        out_specs=spec,
        check_vma=False,  # the filter's scans start from run-invariant constants
    )
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(meas).compile(compiler_options=filter_compiler_options())
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()  # of one device's program
    peak = None
    if mem is not None:
        per_device = mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
        peak = int(ndev * per_device)
    t = _best_of(compiled, meas, repeat=2)
    pose, mapped = jax.tree.map(lambda a: np.asarray(a)[:runs], compiled(meas))
    n = 3 + 2 * capacity
    rate = runs * epochs / t
    itemsize = meas.controls.dtype.itemsize
    bw = pass_bandwidth((runs, n, n), dtype=meas.controls.dtype, devices=sharding.mesh.devices.flat)
    achieved = 2 * itemsize * n * n * rate
    return {
        "capacity": capacity,
        "state_dim": n,
        "runs": runs,
        "devices": ndev,
        "group": group,
        "padded_runs": pad,
        "final_pose_mean": pose[:, -1].mean(axis=0).tolist(),  # a check of what was computed
        "landmarks_mapped_mean": float(mapped.mean()),
        "epochs": epochs,
        "compile_seconds": compile_s,
        "seconds": t,
        "run_epochs_per_second": rate,
        "xla_peak_bytes": peak,
        "covariance_bytes_per_second": achieved,
        "pass_bandwidth_bytes_per_second": bw,
        "roofline_fraction": achieved / bw,
    }
