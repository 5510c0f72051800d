"""Benchmarks behind ``jaxslam bench``: throughput, compile time, working set and the memory
roofline of EKF-SLAM, measured side by side in one process (timing lives here and in
``experiments/``, never in tests).

```python
import jax
jax.config.update("jax_enable_x64", True)
from jaxslam import bench, scenarios

rows = bench.montecarlo_rates(scenarios.loop(), runs=[1, 100])
cold_warm = bench.fresh_process_compile(runs=10)  # jaxslam montecarlo in two new processes
row = bench.capacity_row(scenarios.loop(), capacity=100, runs=100, epochs=50)
cost = bench.gradient_cost(scenarios.loop(), runs=10)  # gradient vs forward, time and memory
print("\n".join(bench.gradient_table(cost)))
rows = bench.dynamax_rates(scenarios.loop(), runs=[1, 100])  # needs jaxslam[bench]
```

The plain-numpy comparison (a per-run loop of the same filter) needs the repository's
independent numpy reference and is in ``experiments/bench_montecarlo.py``. The comparison
with dynamax's generic EKF (`dynamax_rates`, `KnownMapEKF`) needs the benchmark-only extra
``pip install 'jaxslam[bench]'``; dynamax is imported on first use only.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ._misc import wrap_angle
from ._xla import filter_compiler_options
from .filters import EKFSLAM, EKFState, SaveAt, run_filter
from .models import AbstractMotionModel, NoiseParams
from .montecarlo import default_chunk_size, montecarlo
from .sim import Measurements, Scenario, simulate, simulate_epoch

__all__ = [
    "GRADIENT_MODES",
    "KnownMapEKF",
    "capacity_row",
    "dynamax_rates",
    "gradient_cost",
    "gradient_table",
    "montecarlo_rates",
    "pass_bandwidth",
]


def _best_of(fn, *args, repeat: int = 3) -> float:
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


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


# `gradient_cost`'s modes: the `checkpoint_every` each differentiates with (a function of K)
# and whether the EKF's hand-written reverse rules run (False: JAX's autodiff of its plain
# kernels, the comparison for the rules).
GRADIENT_MODES = {
    "reverse, remat": (lambda K: _segments(K, 1), True),
    "reverse, remat, autodiff": (lambda K: _segments(K, 1), False),
    "reverse, nested remat": (lambda K: _segments(K, 2), True),
    "reverse, no remat": (lambda K: K, True),
    "reverse, no remat, autodiff": (lambda K: None, False),
}
_GRADIENT_REFERENCES = ("reverse, no remat, autodiff", "reverse, remat, autodiff")


def _segments(K, levels):
    from .tuning import default_checkpoint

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

    from . import tuning as jt

    unknown = sorted(set(modes) - set(GRADIENT_MODES) - {"forward"})
    if unknown:
        raise ValueError(
            f"gradient_cost: unknown modes {unknown}; choose from {list(GRADIENT_MODES)}"
        )
    filt = EKFSLAM.from_scenario(scenario, association=association)
    plain = _PlainKernels(
        **{f.name: getattr(filt, f.name) for f in dataclasses.fields(filt) if f.init}
    )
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


class _PlainKernels(EKFSLAM):
    """`EKFSLAM` that keeps its plain kernels in a run set up for reverse mode (JAX's autodiff
    of them, the comparison for the hand-written reverse rules)."""

    def for_reverse_mode(self):
        return self


def fresh_process_compile(runs: int, cli_args: Sequence[str] = ()) -> dict[str, float]:
    """First-call compile time of the main job in a new process (``jaxslam montecarlo --runs
    runs *cli_args``), once with an empty persistent compilation cache and once more with the
    cache that run filled: what a user waits for on a machine's first run, and on every later
    run of the same study (the warm figure is the tracing and lowering that the cache cannot
    skip). Each is a subprocess with its own throwaway cache; ``*_compile_seconds`` come from
    its ``summary.json``."""
    out = {"runs": runs}
    with tempfile.TemporaryDirectory(prefix="jaxslam-bench-") as tmp:
        for name in ("empty_cache", "warm_cache"):
            folder = os.path.join(tmp, name)
            cmd = [sys.executable, "-m", "jaxslam", "montecarlo", "--runs", str(runs), "--quiet"]
            cmd += ["--out", folder, "--compile-cache", os.path.join(tmp, "cache"), *cli_args]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(
                    f"bench: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}"
                )
            with open(os.path.join(folder, "summary.json")) as f:
                out[f"{name}_compile_seconds"] = json.load(f)["compile_seconds"]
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


# -- dynamax's generic EKF on the same problem ---------------------------------------------------

_DYNAMAX_HINT = (
    "the dynamax comparison needs dynamax, a benchmark-only extra: pip install 'jaxslam[bench]'"
)


def _import_dynamax():
    """``(ParamsNLGSSM, extended_kalman_filter)`` from dynamax, imported on first use."""
    try:
        with warnings.catch_warnings():
            # tfp-nightly (a dynamax dependency) reads a deprecated jax.core attribute on import.
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter
    except ImportError as e:
        raise ImportError(f"{_DYNAMAX_HINT} ({e})") from e
    return ParamsNLGSSM, extended_kalman_filter


def _epoch_noise(motion: AbstractMotionModel, Q, pose, controls, dt):
    """The pose after one epoch's steps and the control noise they add to it,
    ``sum_s Phi_(s+1..S) F_u,s Q F_u,s^T Phi_(s+1..S)^T`` (the recursion
    ``P <- F_x P F_x^T + F_u Q F_u^T`` of `EKFSLAM.predict` started from zero)."""

    def step(carry, inp):
        x, sig = carry
        u, h = inp
        Fx, Fu = motion.jacobians(x, u, h)
        return (motion(x, u, h), Fx @ sig @ Fx.T + Fu @ Q @ Fu.T), None

    (x, sig), _ = jax.lax.scan(step, (pose, jnp.zeros((3, 3), pose.dtype)), (controls, dt))
    return x, sig


def _psd_sqrt(A):
    """A ``G`` with ``G G^T = A`` for a symmetric PSD ``A`` (symmetric eigen-decomposition:
    unlike Cholesky it is exact for the near-singular noise of a vehicle driving straight)."""
    lam, V = jnp.linalg.eigh(A)
    return V * jnp.sqrt(jnp.clip(lam, 0.0))


class KnownMapEKF(eqx.Module):
    """One EKF-SLAM problem posed both to jaxslam's `EKFSLAM` and to dynamax's generic
    ``extended_kalman_filter``, so that the two compute the same posterior (the
    side-by-side benchmark `dynamax_rates` times them; the test suite checks they agree).

    The state is fixed for the whole run: the pose (the scenario's known start, zero
    covariance) and every landmark of the map, initialised at its true position with covariance
    ``landmark_std**2 I``, so both filters carry ``n = 3 + 2N`` dimensions from the first epoch
    on and association is known (the measurements' ids; nothing is ever augmented).

    dynamax filters a model ``z_t = f(z_(t-1), u_t) + N(0, Q)``, ``y_t = h(z_t, u_t) + N(0, R)``
    with a fixed ``Q``, a fixed ``R`` and a fixed emission size. The problem is posed to it as
    follows:

    - *Time*: dynamax conditions on ``y_t`` and then predicts, jaxslam predicts and then
      updates; a leading step with no observation aligns them (dynamax step ``t`` is jaxslam's
      epoch ``t - 1``).
    - *Inputs*: each step's ``u_t`` packs the epoch's ``S`` controls and step lengths, the
      observation slots' landmark ids and the observations themselves (`dynamax_data`).
    - *Dynamics*: ``f`` drives the pose through the epoch's steps with the same `Bicycle`;
      landmarks are static. jaxslam's process noise is the control noise mapped through the
      control Jacobians at the estimate (``F_u Q F_u^T`` per step), which a fixed ``Q`` cannot
      express. With ``noise_states=True`` three noise states ``w ~ N(0, I)`` are appended: ``f``
      adds ``G w`` to the pose, with ``G G^T`` the epoch's propagated control noise at the
      current estimate (`_epoch_noise`; ``G`` is held constant for the Jacobian, which is exact
      because the mean of ``w`` is zero), and resets ``w`` to 0, so the fixed
      ``Q = blockdiag(0, I_3)`` restores its covariance each step and dynamax's ``F P F^T + Q``
      is jaxslam's prediction exactly, on a state of ``n + 3``. With ``noise_states=False`` the
      state is exactly ``n`` and ``Q`` is the closest fixed covariance (`fixed_noise`: the noise
      of one epoch driving straight ahead at the nominal speed): the same work, not the same
      numbers.
    - *Observations*: ``M`` fixed slots (the scenario's ``max_obs``), each ``(range, bearing)``
      of the landmark whose id the inputs give. An empty slot's emission is the constant 0 and
      its observation is 0: its Jacobian rows and its innovation are zero, so ``S`` is
      block-diagonal between empty and observed slots and the gain has zero columns for the
      empty ones, which then change nothing (they only add constants to dynamax's
      log-likelihood).
    - *Bearing wrap*: dynamax's innovation is the plain difference ``y - h``. The emission's
      bearing is ``b_obs - wrap(b_obs - b_pred)`` (the observed bearing read from the inputs),
      whose difference from the observation is jaxslam's wrapped innovation, with the same
      Jacobian.
    - *Units*: dynamax regularises ``S`` with a fixed ``1e-9 I`` before solving for the gain;
      the emissions are expressed in ``1/scale`` units (default millimetres and milliradians),
      which shrinks that perturbation by ``scale**2`` (to ~1e-12 relative) and leaves the
      posterior unchanged.
    - *Heading*: jaxslam wraps the heading after each update, dynamax does not (the motion
      model wraps it at the next prediction): the filtered headings agree modulo ``2 pi``.
    """

    filt: EKFSLAM
    noise: NoiseParams
    start_pose: Float[Array, " 3"]
    landmarks: Float[Array, "N 2"]
    fixed_noise: Float[Array, "3 3"]
    landmark_std: float = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    slots: int = eqx.field(static=True)
    noise_states: bool = eqx.field(static=True)
    scale: float = eqx.field(static=True)

    @classmethod
    def from_scenario(
        cls,
        scenario: Scenario,
        *,
        landmark_std: float = 1.0,
        noise: NoiseParams | None = None,
        noise_states: bool = True,
        scale: float = 1e3,
        **filter_kwargs,
    ) -> KnownMapEKF:
        """The problem on `scenario`'s map with its vehicle, sensor and (by default) its true
        noise; `filter_kwargs` go to `EKFSLAM.from_scenario` (``association="known"``, capacity
        the number of landmarks)."""
        if not landmark_std > 0:
            raise ValueError(f"KnownMapEKF: landmark_std must be > 0, got {landmark_std}")
        if not scale > 0:
            raise ValueError(f"KnownMapEKF: scale must be > 0, got {scale}")
        filt = EKFSLAM.from_scenario(scenario, association="known", **filter_kwargs)
        if filt.capacity != scenario.num_landmarks:
            raise ValueError("KnownMapEKF: the filter must hold exactly the map's landmarks")
        noise = scenario.noise() if noise is None else noise
        S = scenario.steps_per_epoch
        dtype = scenario.landmarks.dtype
        straight = jnp.tile(jnp.asarray([scenario.params["speed"], 0.0], dtype), (S, 1))
        _, fixed = _epoch_noise(
            filt.motion,
            noise.Q.astype(dtype),
            jnp.zeros(3, dtype),
            straight,
            jnp.full(S, scenario.params["dt"], dtype),
        )
        return cls(
            filt=filt,
            noise=noise,
            start_pose=jnp.asarray(scenario.params["start_pose"], dtype),
            landmarks=scenario.landmarks,
            fixed_noise=fixed,
            landmark_std=float(landmark_std),
            steps=S,
            slots=scenario.max_obs,
            noise_states=bool(noise_states),
            scale=float(scale),
        )

    @property
    def state_dim(self) -> int:
        """``n = 3 + 2N``, jaxslam's state (dynamax's is ``n + 3`` with `noise_states`)."""
        return 3 + 2 * self.filt.capacity

    @property
    def dynamax_state_dim(self) -> int:
        return self.state_dim + (3 if self.noise_states else 0)

    # -- jaxslam ------------------------------------------------------------------------------
    def jaxslam_init(self) -> EKFState:
        """`EKFSLAM.init` at the start pose, then every slot active: landmark ``j`` (true id
        ``j``) at its true position with covariance ``landmark_std**2 I``."""
        filt = self.filt
        N = filt.capacity
        state = filt.init(self.noise, self.start_pose, jnp.zeros((3, 3), self.start_pose.dtype))
        var = jnp.asarray(self.landmark_std**2, state.cov.dtype)
        mean = state.mean.at[3:].set(self.landmarks.reshape(-1))
        cov = state.cov.at[3:, 3:].set(var * jnp.eye(2 * N, dtype=state.cov.dtype))
        return eqx.tree_at(
            lambda s: (s.mean, s.cov, s.active, s.slot_id),
            state,
            (mean, cov, jnp.ones(N, bool), jnp.arange(N, dtype=jnp.int32)),
        )

    def jaxslam_filter(self, meas: Measurements, *, states: bool = False):
        """jaxslam's EKF (`EKFSLAM.predict` then `update`, one ``lax.scan``) over `meas`.

        **Returns:** with `states`, the filtered means ``(K, n)`` and covariances ``(K, n, n)``;
        otherwise the summed innovation log-likelihood (a scalar, for timing).
        """
        filt, noise = self.filt, self.noise

        def body(state, m):
            state = filt.predict(state, noise, m.controls, m.dt)
            state, info = filt.update(state, noise, m)
            return state, ((state.mean, state.cov) if states else None, info.loglik)

        _, (out, loglik) = jax.lax.scan(body, self.jaxslam_init(), meas)
        return out if states else jnp.sum(loglik)

    # -- dynamax ------------------------------------------------------------------------------
    def _unpack(self, u):
        S, M = self.steps, self.slots
        controls = u[: 2 * S].reshape(S, 2)
        dt = u[2 * S : 3 * S]
        ids = jnp.round(u[3 * S : 3 * S + M]).astype(jnp.int32)
        z = u[3 * S + M :].reshape(M, 2)
        return controls, dt, ids, z

    def dynamax_data(self, meas: Measurements) -> tuple[Array, Array]:
        """dynamax's ``(emissions (K+1, 2M), inputs (K+1, 3S + 3M))`` of one run's `meas`: a
        leading step with no observation, then one step per epoch. Inputs pack the controls,
        step lengths, slot ids (``-1``: empty slot) and observations."""
        K = meas.z.shape[0]
        dtype = meas.z.dtype
        z = jnp.where(meas.valid[..., None], meas.z, 0.0)
        ids = jnp.where(meas.valid, meas.ids, -1).astype(dtype)
        inputs = jnp.concatenate(
            [meas.controls.reshape(K, -1), meas.dt, ids, z.reshape(K, -1)], axis=1
        )
        ids_at = slice(3 * self.steps, 3 * self.steps + self.slots)
        first = jnp.zeros_like(inputs[:1]).at[0, ids_at].set(-1.0)  # no observation
        inputs = jnp.concatenate([first, inputs])
        emissions = self.scale * jnp.concatenate([jnp.zeros_like(z[:1]), z]).reshape(K + 1, -1)
        return emissions, inputs

    def dynamax_params(self):
        """dynamax's ``ParamsNLGSSM`` of the problem (see the class docstring)."""
        ParamsNLGSSM, _ = _import_dynamax()
        motion, sensor = self.filt.motion, self.filt.sensor
        N, M, n = self.filt.capacity, self.slots, self.state_dim
        dtype = self.landmarks.dtype
        Q = self.noise.Q.astype(dtype)
        R = self.noise.R.astype(dtype)

        def dynamics(x, u):
            controls, dt, _, _ = self._unpack(u)

            def drive(xv, inp):
                return motion(xv, *inp), None

            xv, _ = jax.lax.scan(drive, x[:3], (controls, dt))
            if not self.noise_states:
                return x.at[:3].set(xv)
            _, sig = _epoch_noise(motion, Q, jax.lax.stop_gradient(x[:3]), controls, dt)
            xv = xv + _psd_sqrt(sig) @ x[n:]
            return jnp.concatenate([xv, x[3:n], jnp.zeros(3, x.dtype)])

        def emission(x, u):
            _, _, ids, z = self._unpack(u)
            valid = ids >= 0
            lm = x[3:n].reshape(N, 2)[jnp.clip(ids, 0, N - 1)]
            zhat = jax.vmap(sensor, (None, 0))(x[:3], lm)
            bearing = z[:, 1] - wrap_angle(z[:, 1] - zhat[:, 1])
            h = jnp.stack([zhat[:, 0], bearing], axis=-1)
            return self.scale * jnp.where(valid[:, None], h, 0.0).reshape(-1)

        var = jnp.asarray(self.landmark_std**2, dtype)
        d = self.dynamax_state_dim
        mean0 = jnp.zeros(d, dtype).at[:3].set(self.start_pose).at[3:n].set(self.landmarks.ravel())
        cov0 = jnp.zeros((d, d), dtype).at[3:n, 3:n].set(var * jnp.eye(2 * N, dtype=dtype))
        Qd = jnp.zeros((d, d), dtype)
        if self.noise_states:
            cov0 = cov0.at[n:, n:].set(jnp.eye(3, dtype=dtype))
            Qd = Qd.at[n:, n:].set(jnp.eye(3, dtype=dtype))
        else:
            Qd = Qd.at[:3, :3].set(self.fixed_noise)
        return ParamsNLGSSM(
            initial_mean=mean0,
            initial_covariance=cov0,
            dynamics_function=dynamics,
            dynamics_covariance=Qd,
            emission_function=emission,
            emission_covariance=self.scale**2 * jnp.kron(jnp.eye(M, dtype=dtype), R),
        )

    def dynamax_filter(self, emissions: Array, inputs: Array, *, states: bool = False):
        """dynamax's ``extended_kalman_filter`` over one run's `dynamax_data`.

        **Returns:** with `states`, the filtered means ``(K, n)`` and covariances ``(K, n, n)``
        of jaxslam's epochs (the leading step and the noise states left out); otherwise
        dynamax's marginal log-likelihood (for timing; it differs from jaxslam's by the
        constants of the empty slots and the units).
        """
        _, ekf = _import_dynamax()
        fields = ["filtered_means", "filtered_covariances"] if states else []
        post = ekf(self.dynamax_params(), emissions, inputs=inputs, output_fields=fields)
        if not states:
            return post.marginal_loglik
        n = self.state_dim
        return post.filtered_means[1:, :n], post.filtered_covariances[1:, :n, :n]


@functools.partial(jax.jit, static_argnums=2)
def _simulate_head(key: PRNGKeyArray, scenario: Scenario, epochs: int) -> Measurements:
    """The first `epochs` epochs of ``simulate(key, scenario).measurements`` (the same numbers:
    epoch ``k`` uses ``fold_in(key, k)``), without simulating the rest."""
    ks = jnp.arange(epochs)
    keys = jax.vmap(jr.fold_in, (None, 0))(key, ks)
    data = jax.vmap(simulate_epoch, (0, 0, None, None))(keys, ks, scenario, scenario.noise())
    return data.measurements


def _compiled_rate(fn, problem, data, repeat: int) -> tuple[float, float]:
    """``(compile seconds, best-of-`repeat` seconds)`` of ``jit(vmap(fn))(problem, *data)``
    (the problem shared, the data batched over runs)."""
    f = jax.jit(jax.vmap(fn, in_axes=(None,) + (0,) * len(data)))
    t0 = time.perf_counter()
    compiled = f.lower(problem, *data).compile(compiler_options=filter_compiler_options())
    compile_s = time.perf_counter() - t0
    return compile_s, _best_of(compiled, problem, *data, repeat=repeat)


def _default_epochs(scenario: Scenario, runs: int, budget: int = 2_000) -> int:
    """Epochs timed at `runs` runs: about `budget` run-epochs (dynamax does a few thousand a
    second), at least 10, at most the scenario's. The state's size is fixed, so an epoch costs
    the same throughout a run and a few epochs measure the rate."""
    return min(scenario.num_epochs, max(10, budget // runs))


def dynamax_rates(
    scenario: Scenario,
    runs: Sequence[int],
    *,
    epochs: int | Sequence[int] | None = None,
    landmark_std: float = 1.0,
    same_size: bool = True,
    seed: int = 0,
    repeat: int = 3,
) -> list[dict[str, Any]]:
    """Run-epochs per second of jaxslam's `EKFSLAM` and of dynamax's generic
    ``extended_kalman_filter``, side by side in this process, on the same simulated runs of
    `scenario` posed as `KnownMapEKF` (every landmark in the state from the start at its true
    position, std `landmark_std`; known association).

    Each filter is ``jax.jit(jax.vmap(...))`` over the runs, compiled first and timed best of
    `repeat` (``block_until_ready``); the simulation and dynamax's input packing are outside
    the timing. Three filters per row:

    - ``jaxslam``: `EKFSLAM` (batch Cholesky update) on ``n = 3 + 2N``;
    - ``dynamax``: dynamax computing the same posterior (the test suite checks it to 1e-8) on
      ``n + 3`` (the control-noise states, see `KnownMapEKF`);
    - ``dynamax_same_size`` (if `same_size`): dynamax on exactly ``n`` with a fixed process
      noise: the same work, not the same numbers.

    dynamax's rates count its ``K + 1`` steps (its leading no-observation step included), which
    favours it by ``1/K``. Ratios are jaxslam's rate over dynamax's.

    **Arguments:**

    - `scenario`: the `Scenario` (e.g. ``jaxslam.data.load_webmap(...)``).
    - `runs`: the numbers of runs, one row each.
    - `epochs`: epochs timed (the first ones of each run): one number for every row, one per
      row, or ``None`` (about 2,000 run-epochs a row, at least 10, at most the scenario's).
    - `landmark_std`, `seed`, `repeat`: see above.

    **Returns:** one dict per row (rates, compile and run seconds, ratios).

    **Raises:** `ImportError` naming ``pip install 'jaxslam[bench]'`` without dynamax.
    """
    _import_dynamax()
    runs = [int(r) for r in runs]
    if epochs is None:
        per_row = [_default_epochs(scenario, r) for r in runs]
    elif isinstance(epochs, int):
        per_row = [min(epochs, scenario.num_epochs)] * len(runs)
    else:
        per_row = [min(int(e), scenario.num_epochs) for e in epochs]
        if len(per_row) != len(runs):
            raise ValueError(f"dynamax_rates: {len(per_row)} epoch counts for {len(runs)} rows")
    if any(r < 1 for r in runs) or any(e < 1 for e in per_row):
        raise ValueError("dynamax_rates: runs and epochs must be positive")
    exact = KnownMapEKF.from_scenario(scenario, landmark_std=landmark_std)
    variants = {"dynamax": exact}
    if same_size:
        variants["dynamax_same_size"] = KnownMapEKF.from_scenario(
            scenario, landmark_std=landmark_std, noise_states=False
        )
    to_dynamax = jax.jit(jax.vmap(KnownMapEKF.dynamax_data, in_axes=(None, 0)))
    out = []
    for r, K in zip(runs, per_row):
        keys = jr.split(jr.key(seed), r)
        meas = jax.block_until_ready(jax.vmap(_simulate_head, (0, None, None))(keys, scenario, K))
        c, t = _compiled_rate(KnownMapEKF.jaxslam_filter, exact, (meas,), repeat)
        rate = r * K / t
        row: dict[str, Any] = {
            "runs": r,
            "epochs": K,
            "state_dim": exact.state_dim,
            "slots": exact.slots,
            "jaxslam_compile_seconds": c,
            "jaxslam_seconds": t,
            "jaxslam_run_epochs_per_second": rate,
        }
        data = jax.block_until_ready(to_dynamax(exact, meas))
        for name, problem in variants.items():
            c, t = _compiled_rate(KnownMapEKF.dynamax_filter, problem, data, repeat)
            row[f"{name}_state_dim"] = problem.dynamax_state_dim
            row[f"{name}_compile_seconds"] = c
            row[f"{name}_seconds"] = t
            row[f"{name}_run_epochs_per_second"] = r * (K + 1) / t
            row[f"ratio_{name}"] = rate / row[f"{name}_run_epochs_per_second"]
        out.append(row)
    return out
