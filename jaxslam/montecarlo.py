"""Monte Carlo studies: simulate + filter + metrics for many runs in one compiled function."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import PRNGKeyArray

from . import metrics
from ._solution import RESULTS
from .filters import DISCARDED, INVALID, AbstractFilter, SaveAt, run_filter
from .models import NoiseParams
from .sim import Scenario, simulate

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
      ``landmarks``;
    - `example`: run 0's estimated path ``pose (K, 3)``, ``pose_cov``, the true path ``truth``
      and its final map ``map_mean``, ``map_cov``, ``map_active``, ``map_ids``;
    - `compile_seconds`, `run_seconds`.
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
        codes = [RESULTS[int(c)] for c in np.unique(pr["result"][pr["failed"]])]
        out = {
            "runs": self.runs,
            "epochs": self.epochs,
            "compile_seconds": self.compile_seconds,
            "run_seconds": self.run_seconds,
            "run_epochs_per_second": self.runs * self.epochs / max(self.run_seconds, 1e-12),
            "anees_pose": float(np.nanmean(self.anees_pose)),
            "anees_position": float(np.nanmean(self.anees_position)),
            "nees_band": list(band),
            "nees_band_position": list(self.band(2)),
            "fraction_inside_band": metrics.fraction_inside(self.anees_pose, band),
            "rmse_position": float(np.sqrt(np.nanmean(self.rmse_position**2))),
            "rmse_heading": float(np.sqrt(np.nanmean(self.rmse_heading**2))),
            "rmse_landmarks": mean(pr["landmark_rmse"]),
            "ate": mean(pr["ate"]),
            "nis_mean": float(pr["nis_sum"][good].sum() / nis_count) if nis_count else float("nan"),
            "association_correct_fraction": float(pr["assoc_correct"][good].sum() / decided)
            if decided
            else float("nan"),
            "association_discarded_fraction": float(pr["assoc_discarded"][good].sum() / total)
            if total
            else float("nan"),
            "landmarks_mapped_mean": mean(pr["landmarks"]),
            "failed_runs": self.failed_runs,
            "failure_reasons": [str(c) for c in codes],
        }
        if "neff" in self.series:
            out["mean_neff"] = float(np.nanmean(self.series["neff"]))
            out["resample_fraction"] = float(np.nanmean(self.series["resampled"]))
            out["distinct_ancestors_final"] = float(self.series["distinct_ancestors"][-1])
        return {k: _jsonable(v) for k, v in out.items()}


def _jsonable(v):
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    return v


def run_metrics(filt: AbstractFilter, trace, data, scenario: Scenario) -> dict[str, jax.Array]:
    """Per-run statistics of one filter run against the simulated truth (vmappable)."""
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
        "ate": metrics.ate(trace.pose[:, :2], data.truth.pose[:, :2]),
        "landmark_rmse": metrics.landmark_rmse(means, active, ids, scenario.landmarks),
        "nis_sum": jnp.sum(jnp.where(upd, info.nis, 0.0)),
        "nis_count": jnp.sum(upd),
        "assoc_total": jnp.sum(valid & (expected != INVALID)),
        "assoc_correct": jnp.sum(valid & (expected != INVALID) & (assoc == expected)),
        "assoc_discarded": jnp.sum(valid & (assoc == DISCARDED)),
        "landmarks": jnp.sum(active),
    }
    for name in _PARTICLE_SERIES:
        if hasattr(info, name):
            out[name] = getattr(info, name).astype(nees_pose.dtype)
    return out


def _chunk_fn(filt_static, scn_static, sim_noise, dyn, keys):
    filt_dyn, params, scn_dyn = dyn
    filt = eqx.combine(filt_dyn, filt_static)
    scenario = eqx.combine(scn_dyn, scn_static)
    pose0 = jnp.asarray(scenario.params["start_pose"], dtype=scenario.course_poses.dtype)

    def one(key):
        k_sim, k_filt = jr.split(key)
        data = simulate(k_sim, scenario, sim_noise)
        trace = run_filter(
            filt,
            params,
            data.measurements,
            init_pose=pose0,
            key=k_filt if filt.needs_key else None,
            saveat=SaveAt(pose=True, info=True),
            throw=False,
        )
        m = run_metrics(filt, trace, data, scenario)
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

    m, ex = jax.vmap(one)(keys)
    return m, jax.tree.map(lambda a: a[0], ex)


def default_chunk_size(filt: AbstractFilter, params: NoiseParams, scenario: Scenario, budget=2**31):
    """Runs per compiled chunk so that one chunk's working set stays near `budget` bytes."""
    shapes = jax.eval_shape(
        lambda: filt.init(params, jnp.zeros(3), jnp.zeros((3, 3)), key=jr.key(0))
    )
    state_bytes = sum(np.prod(s.shape) * s.dtype.itemsize for s in jax.tree.leaves(shapes))
    K, M, S = scenario.num_epochs, scenario.max_obs, scenario.steps_per_epoch
    per_epoch = 8 * (S * 3 + M * 8 + 40)  # measurements, trace and metrics of one epoch
    per_run = K * per_epoch + 6 * state_bytes  # the state and a few update temporaries
    return int(max(1, min(1024, budget // per_run)))


def montecarlo(
    filt: AbstractFilter,
    params: NoiseParams,
    scenario: Scenario,
    *,
    runs: int,
    key: PRNGKeyArray,
    sim_noise: NoiseParams | None = None,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> MonteCarloResult:
    """Run a Monte Carlo study: ``runs`` independent simulations of `scenario`, each filtered.

    Simulation, filtering and the per-run metrics are one compiled, vmapped function, applied
    to chunks of `chunk_size` runs so that memory stays bounded; run ``i`` uses
    ``jax.random.split(key, runs)[i]`` whatever the chunking, so results do not depend on it.
    Runs whose filter failed (non-finite values, capacity exceeded, ...) are flagged in
    ``per_run["failed"]`` and excluded from the averages.

    **Arguments:**

    - `filt`: the filter (e.g. ``EKFSLAM.from_scenario(scenario)``).
    - `params`: the filter's noise parameters.
    - `scenario`: the simulated world.
    - `runs`: number of runs (>= 1).
    - `key`: PRNG key of the study.
    - `sim_noise`: the true noise of the simulation (default ``scenario.noise()``).
    - `chunk_size`: runs per compiled chunk (default: from a 2 GiB working-set estimate).
    - `progress`: called as ``progress(done, runs)`` after each chunk.
    """
    if int(runs) != runs or runs < 1:
        raise ValueError(f"montecarlo: runs must be a positive integer, got {runs!r}")
    runs = int(runs)
    sim_noise = scenario.noise() if sim_noise is None else sim_noise
    if chunk_size is None:
        chunk_size = default_chunk_size(filt, params, scenario)
    chunk_size = int(max(1, min(chunk_size, runs)))
    filt_dyn, filt_static = eqx.partition(filt, eqx.is_array)
    scn_dyn, scn_static = eqx.partition(scenario, eqx.is_array)
    fn = jax.jit(lambda dyn, keys: _chunk_fn(filt_static, scn_static, sim_noise, dyn, keys))
    keys = jr.split(key, runs)
    dyn = (filt_dyn, params, scn_dyn)
    t0 = time.perf_counter()
    compiled = fn.lower(dyn, keys[:chunk_size]).compile()
    compile_seconds = time.perf_counter() - t0

    acc = _Accumulator(runs)
    example = None
    t0 = time.perf_counter()
    for start in range(0, runs, chunk_size):
        stop = min(start + chunk_size, runs)
        k = keys[start:stop]
        if stop - start < chunk_size:  # pad the last chunk: same shapes, no recompilation
            k = jnp.concatenate(
                [k, jnp.broadcast_to(k[:1], (chunk_size - (stop - start),) + k.shape[1:])]
            )
        m, ex = compiled(dyn, k)
        m = jax.tree.map(lambda a: np.asarray(a)[: stop - start], m)
        if example is None:
            example = jax.tree.map(np.asarray, ex)
        acc.add(start, m)
        if progress is not None:
            progress(stop, runs)
    run_seconds = time.perf_counter() - t0
    return acc.result(scenario, example, compile_seconds, run_seconds)


class _Accumulator:
    """Streams chunk results into per-epoch sums over good runs and per-run arrays."""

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
        "landmarks",
    )
    _SERIES = ("nees_pose", "nees_position", "sq_position", "sq_heading") + _PARTICLE_SERIES

    def __init__(self, runs: int):
        self.runs = runs
        self.per_run: dict[str, np.ndarray] = {}
        self.sums: dict[str, np.ndarray] = {}
        self.count = 0

    def add(self, start: int, m: dict[str, np.ndarray]) -> None:
        for name in self._PER_RUN:
            a = m[name]
            if name not in self.per_run:
                self.per_run[name] = np.zeros((self.runs,) + a.shape[1:], a.dtype)
            self.per_run[name][start : start + a.shape[0]] = a
        good = ~m["failed"]
        self.count += int(good.sum())
        for name in self._SERIES:
            if name in m:
                s = np.where(good[:, None], m[name], 0.0).sum(axis=0)
                self.sums[name] = self.sums.get(name, 0.0) + s

    def result(self, scenario, example, compile_seconds, run_seconds) -> MonteCarloResult:
        n = self.count
        K = scenario.num_epochs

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
            example=example,
            compile_seconds=compile_seconds,
            run_seconds=run_seconds,
        )
