"""Monte Carlo studies: simulate + filter + metrics for many runs in one compiled function."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import threading
import time
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import PRNGKeyArray

from . import metrics
from ._io import jsonable, write_json, write_npz
from ._solution import RESULTS, result_name
from ._xla import METRICS_COMPILER_OPTIONS, SIMULATOR_COMPILER_OPTIONS, filter_compiler_options
from .filters import DISCARDED, INVALID, NEW, RUN_AXIS, AbstractFilter, SaveAt
from .filters._driver import run_filter_unjitted
from .models import NoiseParams
from .sim import Scenario, Twin

# Per-epoch diagnostics that particle filters report in their info, averaged over runs if present.
_PARTICLE_SERIES = ("neff", "resampled", "distinct_ancestors")


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """What a Monte Carlo study measured. Series have one entry per observation epoch, averaged
    over the runs that did not fail; per-run arrays have one entry per run.

    - `times` ``(K,)``; `anees_pose`, `anees_position` ``(K,)``: average NEES (3 and 2 dof);
      `rmse_position`, `rmse_heading` ``(K,)``; `series`: further per-epoch means (particle
      filters: ``neff``, ``resampled``, ``distinct_ancestors``);
    - `per_run`: ``failed``, ``result`` (a `RESULTS` index), ``ate``, ``landmark_rmse``,
      ``nis_sum``, ``nis_count``, ``assoc_total``, ``assoc_correct``, ``assoc_discarded``,
      the association outcomes (`association_outcomes`: ``assoc_real``, ``assoc_right``,
      ``assoc_wrong``, ``assoc_missed``, ``assoc_clutter``, ``assoc_spurious``),
      ``landmarks``, ``nees_degenerate`` (epochs whose pose covariance is degenerate,
      `jaxslam.metrics.degenerate_covariance`), and per RPE delta ``D`` (``1m``, ``5m``, ``10m``,
      ``1s``, ``10s``; pairs along the true course, `jaxslam.evaluation.rpe_pairs`)
      ``rpe_translation_D`` (m) and ``rpe_rotation_deg_D``, each the RMSE over the run's pairs;
    - `example`: run 0's estimated path ``pose (K, 3)``, ``pose_cov``, the true path ``truth``
      and its final map ``map_mean``, ``map_cov``, ``map_active``, ``map_ids``;
    - `compile_seconds`, `run_seconds`; `devices`: the devices each process sharded a
      chunk's runs over.
    """

    runs: int
    times: np.ndarray
    anees_pose: np.ndarray
    anees_position: np.ndarray
    rmse_position: np.ndarray
    rmse_heading: np.ndarray
    series: dict[str, np.ndarray]
    per_run: dict[str, np.ndarray]
    example: dict[str, np.ndarray]
    compile_seconds: float
    run_seconds: float
    computed_runs: int  # runs computed in this call (the rest were resumed from checkpoints)
    devices: int = 1
    rpe_pairs: dict[str, int] = dataclasses.field(default_factory=dict)  # pairs per RPE delta

    @property
    def epochs(self) -> int:
        return int(self.times.shape[0])

    @property
    def failed_runs(self) -> int:
        return int(self.per_run["failed"].sum())

    @property
    def good_runs(self) -> int:
        return self.runs - self.failed_runs

    def band(self, dof: int = 3, confidence: float = 0.95) -> tuple[float, float]:
        """The two-sided chi-square band of the average NEES over the runs that succeeded."""
        return metrics.nees_band(max(self.good_runs, 1), dof, confidence)

    def summary(self) -> dict[str, Any]:
        """Scalar statistics (JSON-serialisable; NaN where undefined is reported as null)."""
        pr = self.per_run
        good = ~pr["failed"]
        band = self.band(3)

        def mean(a):
            a = np.asarray(a, dtype=float)[good]
            a = a[np.isfinite(a)]
            return float(a.mean()) if a.size else float("nan")

        nis_count = pr["nis_count"][good].sum()
        total = pr["assoc_total"][good].sum()
        decided = total - pr["assoc_discarded"][good].sum()
        codes = [
            "nonfinite NEES (pose covariance not positive definite)"
            if c == RESULTS.successful._value
            else result_name(c)
            for c in np.unique(pr["result"][pr["failed"]])
        ]
        nees_good = self.anees_pose[np.isfinite(self.anees_pose)]
        out = {
            "runs": self.runs,
            "epochs": self.epochs,
            "compile_seconds": self.compile_seconds,
            "run_seconds": self.run_seconds,
            "run_epochs_per_second": self.computed_runs * self.epochs / self.run_seconds
            if self.computed_runs and self.run_seconds > 0
            else float("nan"),
            "resumed_runs": self.runs - self.computed_runs,
            "devices": self.devices,
            "anees_pose": float(np.nanmean(self.anees_pose)),
            "anees_pose_median": float(np.median(nees_good)) if nees_good.size else float("nan"),
            "nees_degenerate_fraction": float(pr["nees_degenerate"][good].sum())
            / (int(good.sum()) * self.epochs)
            if "nees_degenerate" in pr and good.any()
            else float("nan"),
            "anees_position": float(np.nanmean(self.anees_position)),
            "nees_band": list(band),
            "nees_band_position": list(self.band(2)),
            "fraction_inside_band": metrics.fraction_inside(self.anees_pose, band),
            "rmse_position": float(np.sqrt(np.nanmean(self.rmse_position**2))),
            "rmse_heading": float(np.sqrt(np.nanmean(self.rmse_heading**2))),
            "rmse_landmarks": mean(pr["landmark_rmse"]),
            "ate": mean(pr["ate"]),
            "rpe": {
                name: {
                    "translation_rmse": mean(pr[f"rpe_translation_{name}"]),
                    "rotation_rmse_deg": mean(pr[f"rpe_rotation_deg_{name}"]),
                    "pairs": pairs,
                }
                for name, pairs in self.rpe_pairs.items()
                if f"rpe_translation_{name}" in pr
            },
            "nis_mean": float(pr["nis_sum"][good].sum() / nis_count) if nis_count else float("nan"),
            "association_correct_fraction": float(pr["assoc_correct"][good].sum() / decided)
            if decided
            else float("nan"),
            "association_discarded_fraction": float(pr["assoc_discarded"][good].sum() / total)
            if total
            else float("nan"),
            "association": _outcome_fractions(pr, good),
            "landmarks_mapped_mean": mean(pr["landmarks"]),
            "failed_runs": self.failed_runs,
            "failure_reasons": [str(c) for c in codes],
            "definitions": DEFINITIONS,
        }
        if "neff" in self.series:
            out["mean_neff"] = float(np.nanmean(self.series["neff"]))
            out["resample_fraction"] = float(np.nanmean(self.series["resampled"]))
            out["distinct_ancestors_final"] = float(self.series["distinct_ancestors"][-1])
        return jsonable(out)


def _outcome_fractions(pr, good) -> dict[str, float]:
    """The association outcomes of the good runs as fractions (`association_outcomes`)."""
    if "assoc_real" not in pr:  # a study written before the outcomes were counted
        return {}
    n = {k: int(pr[f"assoc_{k}"][good].sum()) for k in ("real", "clutter")}

    def frac(k, of):
        return float(pr[f"assoc_{k}"][good].sum() / n[of]) if n[of] else float("nan")

    return {
        "correct": frac("right", "real"),
        "wrong": frac("wrong", "real"),
        "missed": frac("missed", "real"),
        "spurious": frac("spurious", "clutter"),
        "real_detections": n["real"],
        "false_alarms": n["clutter"],
    }


DEFINITIONS = {
    "anees_pose": "mean over epochs of the pose NEES (3 dof) averaged over the good runs",
    "anees_pose_median": "median over epochs of the same average",
    "nees_degenerate_fraction": "fraction of good run-epochs whose pose covariance claims a "
    "variance below 1e-12 (m^2, rad^2) in some direction or is not positive definite "
    "(jaxslam.metrics.degenerate_covariance); their NEES is in the averages",
    "nees_band": "two-sided 95 % chi-square band of the average NEES over the good runs",
    "fraction_inside_band": "fraction of epochs whose average pose NEES lies in nees_band",
    "ate": "mean over good runs of the position RMSE at the epochs after the least-squares "
    "rigid alignment of the run's path onto the true one (Horn/Umeyama, no scale)",
    "rpe": "per delta (m: path length, s: time along the true course; consecutive pairs as "
    "evo's): mean over good runs of each run's RMSE of the translation part (m) and rotation "
    "angle (deg) of (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)",
    "association": "correct, wrong and missed: fractions of the good runs' detections of "
    "real landmarks that update their own landmark (or start it when first seen), update "
    "another one, or neither; spurious: fraction of the false alarms that update or start a "
    "landmark (jaxslam.montecarlo.association_outcomes)",
    "failed_runs": "runs whose filter failed (non-finite values, capacity exceeded, ...) or "
    "whose NEES is not finite: left out of every average",
}


def rpe_pairs(scenario: Scenario | Twin) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The RPE pairs of a scenario's epochs along its true course, by name (``"1m"``, ...,
    ``"10s"``; the deltas of `jaxslam.evaluation`); a delta longer than the course has none."""
    from .evaluation import RPE_DISTANCES, RPE_SECONDS, rpe_pairs as pairs_of

    poses = scenario.epoch_poses
    t = scenario.epoch_times
    out = {}
    for deltas, unit in ((RPE_DISTANCES, "m"), (RPE_SECONDS, "s")):
        for d in deltas:
            i, j = pairs_of(poses, d, unit, t)
            if len(i):
                out[f"{d:g}{unit}"] = (i, j)
    return out


def association_outcomes(assoc, expected, valid, ids) -> dict[str, jax.Array]:
    """Counts of one run's association outcomes against the truth (the ids the simulator
    knows; vmappable). A detection of a real landmark (id >= 0) is *correct* if it updates the
    landmark's slot, or starts a landmark on its first sighting; *wrong* if it updates another
    slot (or, on a first sighting, any slot); *missed* otherwise (discarded, refused for
    capacity, or a re-sighting that starts a duplicate). These three partition the real
    detections (``assoc_real``). A false alarm (id -1, ``assoc_clutter``) is *spurious* if it
    updates a landmark or starts one, and rejected otherwise."""
    real = valid & (ids >= 0)
    clutter = valid & (ids < 0)
    uses = assoc >= 0
    first_started = (expected == NEW) & (assoc == NEW)
    return {
        "assoc_real": jnp.sum(real),
        "assoc_right": jnp.sum(real & ((uses & (assoc == expected)) | first_started)),
        "assoc_wrong": jnp.sum(real & uses & (assoc != expected)),
        "assoc_missed": jnp.sum(real & ~uses & ~first_started),
        "assoc_clutter": jnp.sum(clutter),
        "assoc_spurious": jnp.sum(clutter & (uses | (assoc == NEW))),
    }


def run_metrics(
    filt: AbstractFilter,
    trace,
    data,
    scenario: Scenario | Twin,
    rpe: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, jax.Array]:
    """Per-run statistics of one filter run against the simulated truth (vmappable); `rpe`:
    the RPE pairs (`rpe_pairs`)."""
    err = metrics.pose_error(data.truth.pose, trace.pose)
    nees_pose = metrics.nees(err, trace.pose_cov)
    nees_pos = metrics.nees(err[:, :2], trace.pose_cov[:, :2, :2])
    info = trace.info
    assoc, expected = info.assoc, info.expected
    upd = assoc >= 0
    valid = data.measurements.valid
    means, _, active, ids = filt.map_estimate(trace.final_state)
    failed = (trace.result != RESULTS.successful) | ~jnp.all(jnp.isfinite(nees_pose))
    out = {
        "nees_pose": nees_pose,
        "nees_position": nees_pos,
        "sq_position": jnp.sum(err[:, :2] ** 2, axis=-1),
        "sq_heading": err[:, 2] ** 2,
        "failed": failed,
        "result": trace.result._value,
        "ate": metrics.ate(data.truth.pose, trace.pose),
        "landmark_rmse": metrics.landmark_rmse(means, active, ids, scenario.landmarks),
        "nis_sum": jnp.sum(jnp.where(upd, info.nis, 0.0)),
        "nis_count": jnp.sum(upd),
        "assoc_total": jnp.sum(valid & (expected != INVALID)),
        "assoc_correct": jnp.sum(valid & (expected != INVALID) & (assoc == expected)),
        "assoc_discarded": jnp.sum(valid & (assoc == DISCARDED)),
        **association_outcomes(assoc, expected, valid, data.measurements.ids),
        "landmarks": jnp.sum(active),
        "nees_degenerate": jnp.sum(metrics.degenerate_covariance(trace.pose_cov)),
    }
    for name, (i, j) in (rpe or {}).items():
        tr, rot = metrics.rpe_errors(data.truth.pose, trace.pose, i, j)
        out[f"rpe_translation_{name}"] = jnp.sqrt(jnp.mean(tr**2))
        out[f"rpe_rotation_deg_{name}"] = jnp.degrees(jnp.sqrt(jnp.mean(rot**2)))
    for name in _PARTICLE_SERIES:
        if hasattr(info, name):
            out[name] = getattr(info, name).astype(nees_pose.dtype)
    return out


def _simulate_chunk(scn_static, sim_noise, scn_dyn, keys):
    scenario = eqx.combine(scn_dyn, scn_static)
    return jax.vmap(lambda key: scenario.simulate(jr.split(key)[0], sim_noise))(keys)


_START_STREAM = 0x57A7  # the fold-in of a run's key that draws its initial estimate


def _filter_chunk(filt_static, scn_static, dyn, keys, data):
    filt_dyn, params, scn_dyn = dyn
    filt = eqx.combine(filt_dyn, filt_static)
    scenario = eqx.combine(scn_dyn, scn_static)
    pose0, cov0 = scenario.start_pose, scenario.start_cov  # the covariance is concrete

    def one(key, data):
        k_filt = jr.split(key)[1]  # [0] simulated the run
        init = pose0
        if np.any(cov0):  # each run's initial estimate drawn from the initial covariance
            eps = jr.normal(jr.fold_in(key, _START_STREAM), (3,), pose0.dtype)
            init = pose0 + jnp.asarray(np.sqrt(np.diag(cov0)), pose0.dtype) * eps
        return run_filter_unjitted(
            filt,
            params,
            data.measurements,
            init_pose=init,
            init_cov=jnp.asarray(cov0, pose0.dtype) if np.any(cov0) else None,
            key=k_filt if filt.needs_key else None,
            saveat=SaveAt(pose=True, info=True),
            throw=False,
        )

    return jax.vmap(one, axis_name=RUN_AXIS)(keys, data)


def _metrics_chunk(filt_static, scn_static, dyn, trace, data, rpe=None):
    filt_dyn, _, scn_dyn = dyn
    filt = eqx.combine(filt_dyn, filt_static)
    scenario = eqx.combine(scn_dyn, scn_static)

    def one(trace, data):
        m = run_metrics(filt, trace, data, scenario, rpe)
        means, covs, active, ids = filt.map_estimate(trace.final_state)
        example = {
            "pose": trace.pose,
            "pose_cov": trace.pose_cov,
            "truth": data.truth.pose,
            "map_mean": means,
            "map_cov": covs,
            "map_active": active,
            "map_ids": ids,
        }
        return m, example

    m, ex = jax.vmap(one)(trace, data)
    return m, jax.tree.map(lambda a: a[0], ex)


# Compiled chunk functions of this process, keyed by their lowered program (which holds every
# static choice and constant, so equal text is the same computation), most recent last.
_COMPILED: dict[str, Any] = {}
_COMPILED_MAX = 8
_COMPILED_LOCK = threading.Lock()  # programs are compiled on two threads (`montecarlo`)


def _compile(lowered, options: dict[str, Any] | None = None):
    """``lowered.compile(options)``, reusing the executable of an identical program compiled
    earlier in this process (a repeated study costs its lowering, not XLA's compilation). The
    program's argument structure is part of the key: two studies whose filters differ only in
    static fields the program does not read (the metrics' of ``blocks=()`` and ``(12,)``)
    lower to the same text, but an executable only takes the pytree it was compiled for."""
    text = lowered.as_text() + repr(lowered.in_tree) + repr(sorted((options or {}).items()))
    key = hashlib.sha256(text.encode()).hexdigest()
    with _COMPILED_LOCK:
        if key in _COMPILED:
            _COMPILED[key] = _COMPILED.pop(key)  # most recently used
            return _COMPILED[key]
    compiled = lowered.compile(compiler_options=options)
    with _COMPILED_LOCK:
        _COMPILED[key] = compiled
        while len(_COMPILED) > _COMPILED_MAX:
            del _COMPILED[next(iter(_COMPILED))]
    return compiled


# On a CPU the filter streams each run's state through the cache once per epoch: a chunk whose
# states fit in a few MiB runs from cache, markedly faster than one chunk of every run
# (`jaxslam bench`, docs/PERFORMANCE_HISTORY.md).
_CPU_CHUNK_STATE_BYTES = 4 * 2**20
_CPU_MIN_CHUNK = 32


def default_chunk_size(
    filt: AbstractFilter, params: NoiseParams, scenario: Scenario | Twin, budget: int = 2**31
) -> int:
    """Runs per compiled chunk: one chunk's working set stays near `budget` bytes, and on a CPU
    its filter states near 4 MiB (at least 32 runs), so that they stay in cache."""
    shapes = jax.eval_shape(
        lambda: filt.init(params, jnp.zeros(3), jnp.zeros((3, 3)), key=jr.key(0))
    )
    state_bytes = sum(np.prod(s.shape) * s.dtype.itemsize for s in jax.tree.leaves(shapes))
    K, M, S = scenario.num_epochs, scenario.max_obs, scenario.steps_per_epoch
    per_epoch = 8 * (S * 3 + M * 8 + 40)  # measurements, trace and metrics of one epoch
    per_run = K * per_epoch + 6 * state_bytes  # the state and a few update temporaries
    size = min(1024, budget // per_run)
    if jax.default_backend() == "cpu":
        size = min(size, max(_CPU_MIN_CHUNK, _CPU_CHUNK_STATE_BYTES // state_bytes))
    return int(max(1, size))


def montecarlo(
    filt: AbstractFilter,
    params: NoiseParams,
    scenario: Scenario | Twin,
    *,
    runs: int,
    key: PRNGKeyArray,
    sim_noise: NoiseParams | None = None,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool = False,
    overwrite: bool = False,
    devices: list | None = None,
) -> MonteCarloResult:
    """Run a Monte Carlo study: ``runs`` independent simulations of `scenario`, each filtered.

    Simulation, filtering and the per-run metrics are three compiled, vmapped functions (the
    simulated runs and traces stay on their devices), applied to chunks of `chunk_size` runs so that
    memory stays bounded; run ``i`` uses
    ``jax.random.split(key, runs)[i]`` whatever the chunking, so results do not depend on it.
    Runs whose filter failed (non-finite values, capacity exceeded, ...) are flagged in
    ``per_run["failed"]`` and excluded from the averages.

    Scale: the run axis of each chunk is sharded over `devices` (default: all local devices)
    with ``jax.sharding.NamedSharding``; under ``jax.distributed`` (several processes) each
    process computes every ``process_count``-th chunk and the results are gathered to all
    processes (write outputs from process 0).

    Durability: with `checkpoint_dir`, every finished chunk is written there atomically; with
    ``resume=True`` the chunks already there are loaded instead of recomputed (the directory
    records a fingerprint of the study and refuses a different one), and the final result is
    the same as an uninterrupted study. Without it, a folder that holds another study or an
    unfinished run of this one is refused unless ``overwrite=True`` (a finished run of the
    same study is computed again); a chunk file that cannot be read is computed again.

    **Arguments:**

    - `filt`: the filter (e.g. ``EKFSLAM.from_scenario(scenario)``).
    - `params`: the filter's noise parameters.
    - `scenario`: the simulated world: a `Scenario`, or a log's `Twin`.
    - `runs`: number of runs (>= 1).
    - `key`: PRNG key of the study.
    - `sim_noise`: the true noise of the simulation (default ``scenario.noise()``).
    - `chunk_size`: runs per compiled chunk (default: `default_chunk_size`: a 2 GiB working set,
      on a CPU filter states of ~4 MiB that stay in cache); a chunk is padded to a multiple of
      the number of devices, so the chunks, and a study's checkpoints, do not depend on it.
    - `progress`: called as ``progress(done, runs)`` after each chunk.
    - `checkpoint_dir`, `resume`, `overwrite`: see above.
    - `devices`: the devices to shard runs over (default ``jax.local_devices()``; at most as
      many as a chunk has runs).
    """
    if int(runs) != runs or runs < 1:
        raise ValueError(f"montecarlo: runs must be a positive integer, got {runs!r}")
    runs = int(runs)
    sim_noise = scenario.noise() if sim_noise is None else sim_noise
    devices = list(jax.local_devices() if devices is None else devices)
    ndev = len(devices)
    if chunk_size is None:  # balanced: no chunk mostly padding
        chunk_size = default_chunk_size(filt, params, scenario)
        chunk_size = -(-runs // -(-runs // chunk_size))
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"montecarlo: chunk_size must be a positive integer, got {chunk_size!r}")
    chunk_size = int(min(chunk_size, runs))
    if chunk_size < ndev:  # no device idle on padding
        devices, ndev = devices[:chunk_size], chunk_size
    batch = -(-chunk_size // ndev) * ndev  # runs of a compiled call: a multiple of the devices
    filt_dyn, filt_static = eqx.partition(filt, eqx.is_array)
    scn_dyn, scn_static = eqx.partition(scenario, eqx.is_array)
    keys = jr.split(key, runs)
    dyn = (filt_dyn, params, scn_dyn)
    bounds = [(a, min(a + chunk_size, runs)) for a in range(0, runs, chunk_size)]

    store = None
    if checkpoint_dir is not None:
        store = _ChunkStore(
            checkpoint_dir,
            _fingerprint(filt, params, scenario, sim_noise, key, runs, chunk_size),
            bounds,
            resume=resume,
            overwrite=overwrite,
            lead=jax.process_index() == 0,
        )
    nproc, pid = jax.process_count(), jax.process_index()
    mine = [i for i in range(len(bounds)) if i % nproc == pid]
    todo = [i for i in mine if store is None or not store.has(*bounds[i])]

    mesh = jax.sharding.Mesh(np.asarray(devices), ("runs",))
    run_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    # Three programs per chunk, the simulator's, the filter's and the per-run metrics', so that
    # each is compiled with the options that suit it (and two compile at once, on two
    # threads); the simulated runs and the filter's traces stay on their devices.
    sim_fn = jax.jit(
        lambda scn_dyn, keys: _simulate_chunk(scn_static, sim_noise, scn_dyn, keys),
        in_shardings=(replicated, run_sharding),
        out_shardings=run_sharding,
    )
    filter_fn = jax.jit(
        lambda dyn, keys, data: _filter_chunk(filt_static, scn_static, dyn, keys, data),
        in_shardings=(replicated, run_sharding, run_sharding),
        out_shardings=run_sharding,
    )
    pairs = rpe_pairs(scenario)
    metrics_fn = jax.jit(
        lambda dyn, trace, data: _metrics_chunk(filt_static, scn_static, dyn, trace, data, pairs),
        in_shardings=(replicated, run_sharding, run_sharding),
    )
    compile_seconds = 0.0
    if todo:
        t0 = time.perf_counter()
        k = jax.device_put(_pad_runs(keys[:chunk_size], batch), run_sharding)
        sim_lowered = sim_fn.lower(scn_dyn, k)
        # XLA compiles with the GIL released: the simulator's program, then the metrics',
        # compile on a thread while this one lowers and compiles the filter's.
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            sim_compiled = pool.submit(_compile, sim_lowered, SIMULATOR_COMPILER_OPTIONS)
            filter_lowered = filter_fn.lower(dyn, k, sim_lowered.out_info)
            metrics_compiled = pool.submit(
                _compile,
                metrics_fn.lower(dyn, filter_lowered.out_info, sim_lowered.out_info),
                METRICS_COMPILER_OPTIONS,
            )
            filter_chunk = _compile(filter_lowered, filter_compiler_options(devices[0].platform))
            simulate_chunk = sim_compiled.result()
            metrics_chunk = metrics_compiled.result()
        compile_seconds = time.perf_counter() - t0

    acc = _Accumulator(runs, scenario.num_epochs, _per_run_names(pairs))
    done = computed = 0
    t0 = time.perf_counter()
    for i in mine:
        start, stop = bounds[i]
        if store is not None and store.has(start, stop):
            chunk = store.load(start, stop)
        else:
            k = _pad_runs(keys[start:stop], batch)  # same shapes: no recompilation
            k = jax.device_put(k, run_sharding)
            data = simulate_chunk(scn_dyn, k)
            m, ex = metrics_chunk(dyn, filter_chunk(dyn, k, data), data)
            m = jax.tree.map(lambda a: np.asarray(a)[: stop - start], m)
            ex = jax.tree.map(np.asarray, ex) if start == 0 else None
            chunk = _reduce_chunk(m, ex)
            computed += stop - start
            if store is not None:
                store.save(start, stop, chunk)
        acc.add(start, chunk)
        done += stop - start
        if progress is not None:
            progress(done, runs if nproc == 1 else sum(b - a for a, b in (bounds[j] for j in mine)))
    run_seconds = time.perf_counter() - t0
    if nproc > 1:
        acc.allgather()
    if nproc > 1:
        computed = int(np.sum(multihost_utils_allgather(np.asarray(computed))))
    res = acc.result(scenario, compile_seconds, run_seconds, computed, ndev)
    return dataclasses.replace(res, rpe_pairs={k: len(v[0]) for k, v in pairs.items()})


_OUTCOMES = (
    "assoc_real",
    "assoc_right",
    "assoc_wrong",
    "assoc_missed",
    "assoc_clutter",
    "assoc_spurious",
)
_PER_RUN = (
    "failed",
    "result",
    "ate",
    "landmark_rmse",
    "nis_sum",
    "nis_count",
    "assoc_total",
    "assoc_correct",
    "assoc_discarded",
    *_OUTCOMES,
    "landmarks",
    "nees_degenerate",
)


def _per_run_names(pairs) -> tuple[str, ...]:
    rpe = [f"rpe_{part}_{name}" for name in pairs for part in ("translation", "rotation_deg")]
    return _PER_RUN + tuple(rpe)


_SERIES = ("nees_pose", "nees_position", "sq_position", "sq_heading") + _PARTICLE_SERIES
_RUN_DTYPES = {
    "failed": np.bool_,
    "result": np.int32,
    "nis_count": np.int64,
    "assoc_total": np.int64,
    "assoc_correct": np.int64,
    "assoc_discarded": np.int64,
    **dict.fromkeys(_OUTCOMES, np.int64),
    "landmarks": np.int64,
    "nees_degenerate": np.int64,
}


def _pad_runs(keys: PRNGKeyArray, size: int) -> PRNGKeyArray:
    """`keys` padded to `size` runs with copies of its first (whose results are dropped)."""
    if len(keys) == size:
        return keys
    pad = jnp.broadcast_to(keys[:1], (size - len(keys),) + keys.shape[1:])
    return jnp.concatenate([keys, pad])


def multihost_utils_allgather(x):
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(x)


def _reduce_chunk(m: dict[str, np.ndarray], example: dict | None) -> dict[str, np.ndarray]:
    """A chunk's per-run scalars, its per-epoch sums over the good runs, and its good count."""
    good = ~m["failed"]
    out = {f"run/{k}": v for k, v in m.items() if k not in _SERIES}
    for name in _SERIES:
        if name in m:
            out[f"sum/{name}"] = np.where(good[:, None], m[name], 0.0).sum(axis=0)
    out["good"] = np.asarray(int(good.sum()))
    if example is not None:
        out.update({f"example/{k}": v for k, v in example.items()})
    return out


def _fingerprint(filt, params, scenario, sim_noise, key, runs, chunk_size) -> str:
    """A hash of everything that determines a study's results."""
    h = hashlib.sha256()
    for part in (filt, params, sim_noise):
        dyn, static = eqx.partition(part, eqx.is_array)
        h.update(repr(jax.tree.structure(static)).encode())
        h.update(repr(static).encode())
        for leaf in jax.tree.leaves(dyn):
            a = np.asarray(leaf)
            h.update(str((a.dtype, a.shape)).encode())
            h.update(a.tobytes())
    h.update(json.dumps(scenario.config, sort_keys=True).encode())
    h.update(np.asarray(jr.key_data(key)).tobytes())
    h.update(f"{runs}/{chunk_size}".encode())
    return h.hexdigest()


class _ChunkStore:
    """Finished chunks of one study, one atomically written ``.npz`` file each, and the study's
    fingerprint in ``study.json``.

    A folder that holds another study, or an unfinished run of this one, is refused unless
    `resume` (continue this study) or `overwrite` (delete its chunks and start afresh) says
    what to do with it; a finished run of the same study is simply computed again. A chunk
    file that cannot be read (zero length, truncated) counts as not finished: it is computed
    again, with a warning."""

    def __init__(
        self, folder, fingerprint: str, bounds, *, resume: bool, overwrite=False, lead=True
    ):
        self.folder = os.fspath(folder)
        self.lead = lead  # under jax.distributed only process 0 clears and writes study.json
        self._loaded: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        if os.path.exists(self.folder) and not os.path.isdir(self.folder):
            raise ValueError(f"{self.folder}: the checkpoint folder is an existing file")
        os.makedirs(self.folder, exist_ok=True)
        meta = os.path.join(self.folder, "study.json")
        if os.path.exists(meta):
            old = _read_fingerprint(meta)
            done = sum(os.path.exists(self._path(a, b)) for a, b in bounds)
            finished = old == fingerprint and done == len(bounds)
            if resume and old != fingerprint and not overwrite:
                raise ValueError(
                    f"{self.folder} holds chunks of a different study (other configuration, "
                    "seed, runs or chunk size): refusing to mix them; choose another folder, "
                    "or --overwrite to delete them"
                )
            if not resume and not finished and not overwrite:
                what = (
                    f"an unfinished run of this study ({done} of {len(bounds)} chunks): "
                    "--resume continues it"
                    if old == fingerprint
                    else "the chunks of a different study"
                )
                raise ValueError(
                    f"{self.folder} holds {what}; --overwrite deletes them and starts afresh"
                )
            if (not resume) or old != fingerprint:  # start afresh
                self.clear()
                self._write_meta(meta, fingerprint)
        else:
            self.clear()
            self._write_meta(meta, fingerprint)

    def _write_meta(self, meta, fingerprint):
        if self.lead:
            write_json(meta, {"fingerprint": fingerprint})

    def clear(self) -> None:
        if not self.lead:
            return
        for name in os.listdir(self.folder):
            if name == "study.json" or (name.startswith("chunk-") and name.endswith(".npz")):
                os.unlink(os.path.join(self.folder, name))

    def _path(self, start, stop):
        return os.path.join(self.folder, f"chunk-{start:08d}-{stop:08d}.npz")

    def has(self, start, stop) -> bool:
        """Whether the chunk is finished: its file is there and can be read."""
        path = self._path(start, stop)
        if not os.path.exists(path):
            return False
        try:
            with open(path, "rb") as fh, np.load(fh) as f:  # closed even if np.load fails
                self._loaded[start, stop] = {k: f[k] for k in f.files}
        except Exception as e:  # noqa: BLE001 - zero length, truncated, not an .npz
            warnings.warn(
                f"{path}: a finished chunk that cannot be read ({type(e).__name__}: {e}): "
                "computing it again",
                stacklevel=2,
            )
            os.unlink(path)
            return False
        return True

    def save(self, start, stop, chunk) -> None:
        write_npz(self._path(start, stop), **chunk)

    def load(self, start, stop) -> dict[str, np.ndarray]:
        if (start, stop) not in self._loaded and not self.has(start, stop):
            raise ValueError(f"{self._path(start, stop)}: the chunk is not finished")
        return self._loaded.pop((start, stop))


def _read_fingerprint(meta: str) -> str | None:
    try:
        with open(meta, encoding="utf-8") as f:
            obj = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(
            f"{meta}: not a readable study record ({e}); it may be truncated: --overwrite "
            "deletes the folder's chunks and starts afresh"
        ) from None
    if not isinstance(obj, dict):
        raise ValueError(f"{meta}: not a study record (expected a JSON object)")
    return obj.get("fingerprint")


class _Accumulator:
    """Adds reduced chunks into per-run arrays and per-epoch sums (every field combines by
    addition, so results from several processes gather with one sum)."""

    def __init__(self, runs: int, epochs: int, names: tuple[str, ...] = _PER_RUN):
        self.names = names
        self.runs = runs
        self.epochs = epochs
        self.per_run: dict[str, np.ndarray] = {}
        self.sums: dict[str, np.ndarray] = {}
        self.count = 0
        self.example: dict[str, np.ndarray] | None = None

    def add(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        for k, v in chunk.items():
            kind, _, name = k.partition("/")
            if kind == "run":
                if name not in self.per_run:
                    self.per_run[name] = np.zeros((self.runs,) + v.shape[1:], v.dtype)
                self.per_run[name][start : start + v.shape[0]] = v
            elif kind == "sum":
                self.sums[name] = self.sums.get(name, 0.0) + v
            elif kind == "example":
                self.example = self.example or {}
                self.example[name] = v
        self.count += int(chunk["good"])

    def allgather(self) -> None:
        """Combine the accumulators of all ``jax.distributed`` processes (by summation). The
        example run (run 0) stays with process 0, which writes the outputs."""
        from jax.experimental import multihost_utils

        local = {
            f"run/{n}": self.per_run[n].astype(np.float64)
            if n in self.per_run
            else np.zeros(self.runs)
            for n in self.names
        }
        local.update(
            {
                f"sum/{n}": np.asarray(self.sums.get(n, np.zeros(self.epochs)), np.float64)
                for n in _SERIES
            }
        )
        local["good"] = np.asarray(float(self.count))
        g = multihost_utils.process_allgather(local)  # every leaf gains a leading process axis
        self.per_run = {
            n: g[f"run/{n}"].sum(axis=0).astype(_RUN_DTYPES.get(n, np.float64)) for n in self.names
        }
        self.sums = {
            n: g[f"sum/{n}"].sum(axis=0) for n in _SERIES if n in self.sums or n in _SERIES[:4]
        }
        self.count = int(round(float(g["good"].sum())))

    def result(self, scenario, compile_seconds, run_seconds, computed, devices) -> MonteCarloResult:
        n = self.count
        K = self.epochs

        def mean(name):
            if n == 0 or name not in self.sums:
                return np.full(K, np.nan)
            return np.asarray(self.sums[name]) / n

        series = {name: mean(name) for name in _PARTICLE_SERIES if name in self.sums}
        return MonteCarloResult(
            runs=self.runs,
            times=scenario.epoch_times,
            anees_pose=mean("nees_pose"),
            anees_position=mean("nees_position"),
            rmse_position=np.sqrt(mean("sq_position")),
            rmse_heading=np.sqrt(mean("sq_heading")),
            series=series,
            per_run=self.per_run,
            example=self.example or {},
            compile_seconds=compile_seconds,
            run_seconds=run_seconds,
            computed_runs=computed,
            devices=devices,
        )
