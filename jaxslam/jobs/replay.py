"""Replaying real logs: job functions behind ``jaxslam convert`` and ``jaxslam replay``.

```python
import jax
jax.config.update("jax_enable_x64", True)
from jaxslam.jobs import replay

replay.convert_victoria_park("../shared/data/victoria_park", "vp_log")
summary = replay.replay_job("vp_log", "out_vp", filter="ekf", association="nn")
```

`replay_job` writes to its output folder:

- ``trajectory.tum``: the filter's pose at full rate (the start, after every control step and
  after every scan's update, including scans without detections), ``t x y z qx qy qz qw`` (TUM
  format, as read by the `evo` tool; z = 0, the heading as a rotation about z);
- ``estimates.npz``: the same rows with their covariances and the per-scan NIS and association
  (`jaxslam.evaluation.Estimates`);
- ``map.csv``: ``id,x,y,var_x,cov_xy,var_y,true_id`` for every mapped landmark (``id`` the
  slot; ``true_id`` the id of the observation that created it, empty where unknown);
- ``summary.json``: settings, timing (``seconds`` of filtering without compilation,
  ``compile_seconds``, ``realtime_factor`` = log duration / ``seconds``), ``landmarks``,
  ``nis_mean``, ``fraction_nis_inside_band``, association counts, and the short figures of
  the evaluation (`jaxslam.evaluation.short_summary`: ATE, map error, NEES);
- where the log has ground truth or landmarks, the evaluation (`jaxslam.evaluation`):
  ``evaluation.json``, ``errors.png``, ``groundtruth.tum`` and
  ``trajectory_at_groundtruth.tum``;
- ``map.png``: landmarks with 2-sigma ellipses, the estimated path and the ground truth (e.g.
  GPS) brought into the map frame; ``nis.png``: the NIS of every update over time.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any

import equinox as eqx
import numpy as np

from .. import _names
from .._io import atomic_path, jsonable, write_json
from .._xla import filter_compiler_options
from ..evaluation import Estimates, evaluate_log, short_summary, write_evaluation, write_tum
from ..filters import filter_names

FILTERS = filter_names(simulation=False)  # a log has no truth for the ideal EKF
ASSOCIATIONS = _names.ASSOCIATIONS


@dataclasses.dataclass(frozen=True)
class ReplayResult:
    """The outcome of `replay` (numpy arrays; ``K`` epochs, ``M`` observation slots)."""

    t: np.ndarray  # (K,) epoch times
    pose: np.ndarray  # (K, 3)
    pose_cov: np.ndarray  # (K, 3, 3)
    nis: np.ndarray  # (K, M), 0 where not updated
    assoc: np.ndarray  # (K, M) slot or NEW / DISCARDED / INVALID / DROPPED
    map_mean: np.ndarray  # (N, 2)
    map_cov: np.ndarray  # (N, 2, 2)
    map_active: np.ndarray  # (N,)
    map_ids: np.ndarray  # (N,)
    result: str  # the `RESULTS` name: "successful", "capacity_exceeded", ...
    message: str  # what it means
    dropped_landmarks: int  # new landmarks refused for lack of capacity
    compile_seconds: float
    seconds: float  # filtering time without compilation
    duration: float  # seconds of log replayed
    settings: dict[str, Any]
    estimates: Any = None  # `jaxslam.evaluation.Estimates`: the pose at full rate
    estimates_seconds: float = 0.0  # the time to compute the per-step estimates


def _resolve(log, name, value, default):
    if value is not None:
        return value
    return log.config.filter.get(name, default)


@dataclasses.dataclass(frozen=True)
class ReplayOptions:
    """How a log is replayed (`replay`, `replay_job`; `jaxslam.jobs.tune.tune_log` uses the
    association and capacity). ``None`` means the log's own ``filter`` setting, else the
    default named.

    - `filter`: a name from `jaxslam.filters.filter_names(simulation=False)`: ``"ekf"``
      (`EKFSLAM`), ``"iekf"``, ``"ekf-fej"``, ``"fastslam1"``, ``"fastslam2"`` (with
      `num_particles`).
    - `association`: ``"known"`` (the observations' ids), ``"nn"`` or ``"jcbb"`` (as the filter
      supports them).
    - `capacity`: landmark slots (static; the cost of an EKF epoch grows with its square).
      Default: the log's ``filter.capacity`` (for known association at least 1 + the largest
      id, since slot = id), else 400. Overflow is reported in `ReplayResult.result` and
      `ReplayResult.dropped_landmarks`.
    - `gate_accept`, `gate_new`: the association gates (default: the log's, else 4 and 25).
    - `update`: ``"batch"`` or ``"sequential"`` EKF update.
    - `max_steps`: bound the control steps per epoch (`jaxslam.data.log_epochs`; default:
      the log's ``filter.max_steps``, else the largest number between two scans).
    - `max_dt`: the longest control step accepted (`jaxslam.data.log_epochs`).
    - `min_range`, `max_range`: use only observations in this range (default: the log's
      ``filter`` section, else all).
    - `num_particles`, `seed`: FastSLAM only.
    - `blocks`: EKF only: the leading blocks of slots the state grows through (`EKFSLAM`'s
      `blocks`): a long log is replayed on the slots it has mapped so far, at the price of one
      more copy of the epoch in the compiled program per block. ``"auto"`` (default):
      `EKFSLAM`'s ``"auto"`` where the log is long enough to repay the compile (epochs x
      state size^2 >= 2e9, ~10 s of whole-state filtering on one core), else none (Victoria
      Park, capacity 500: 7 blocks, 4.5x faster, compile 7 -> 34 s); ``0``: none.
    """

    filter: str = "ekf"
    association: str = "nn"
    capacity: int | None = None
    gate_accept: float | None = None
    gate_new: float | None = None
    update: str = "batch"
    max_steps: int | None = None
    min_range: float | None = None
    max_range: float | None = None
    max_dt: float | None = None
    num_particles: int = 100
    seed: int = 0
    blocks: int | tuple[int, ...] | str = "auto"


def _options(options: ReplayOptions | None, overrides: dict[str, Any], who: str) -> ReplayOptions:
    """`options` (default `ReplayOptions()`) with the keyword `overrides`."""
    base = ReplayOptions() if options is None else options
    names = {f.name for f in dataclasses.fields(ReplayOptions)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"{who}: unexpected keyword argument(s) {unknown}")
    return dataclasses.replace(base, **overrides)


def replay(
    log, options: ReplayOptions | None = None, *, noise=None, **overrides: Any
) -> ReplayResult:
    """Run a SLAM filter over a log (`jaxslam.data.Log` or a log folder).

    **Arguments:**

    - `log`: the log, or the path of a log folder.
    - `options`: a `ReplayOptions` (the filter, association, capacity, gates, ...); keyword
      arguments override its fields (``replay(log, filter="fastslam2")``).
    - `noise`: `NoiseParams` overriding the log's noise.

    **Returns:** a `ReplayResult`.
    """
    import jax

    from .. import filters as F
    from .._solution import result_message, result_name

    o = _options(options, overrides, "replay")
    log, filt, params, ep, key, pose0, cov0, st = _setup(log, o, noise=noise)
    meas, cfg, dtype = ep.measurements, log.config, ep.measurements.controls.dtype
    capacity, ga, gn, max_steps = st["capacity"], st["gate_accept"], st["gate_new"], st["max_steps"]
    run = F.run_filter
    args = (filt, params, meas)
    kwargs = dict(init_pose=pose0, init_cov=cov0, key=key, throw=False)
    t0 = time.perf_counter()
    compiled = run.lower(*args, **kwargs).compile(compiler_options=filter_compiler_options())
    t1 = time.perf_counter()
    trace = compiled(*args, **kwargs)
    jax.block_until_ready(trace.pose)
    t2 = time.perf_counter()
    step_pose, step_cov = F.step_estimates(
        filt.motion, params, trace.pose, trace.pose_cov, meas, init_pose=pose0, init_cov=cov0
    )
    est = Estimates.from_run(ep, trace, step_pose, step_cov, pose0, cov0)
    t3 = time.perf_counter()
    # one compiled read-out (op by op it is some twenty small programs, each compiled)
    means, covs, active, ids = eqx.filter_jit(type(filt).map_estimate)(filt, trace.final_state)
    ids = F.original_ids(ids, st.pop("id_table", None))  # the log's own ids
    code = int(trace.result._value)
    dropped = int(np.asarray(trace.final_state.dropped))
    settings = {
        "filter": o.filter,
        "association": o.association,
        "capacity": capacity,
        "gate_accept": ga,
        "gate_new": gn,
        "update": o.update,
        "max_steps": max_steps,
        "min_range": float(
            cfg.filter.get("min_range", 0.0) if o.min_range is None else o.min_range
        ),
        "max_range": jsonable(  # None: no limit
            float(cfg.filter.get("max_range", math.inf) if o.max_range is None else o.max_range)
        ),
        "epochs": int(meas.num_epochs),
        "steps_per_epoch": int(meas.dt.shape[1]),
        "obs_slots": int(meas.z.shape[1]),
        "obs_outside_range_limits": int(ep.dropped_obs),
        "dtype": str(dtype),
        "noise_std": {
            "control": dict(zip(cfg.control_columns, np.asarray(params.control_std).tolist())),
            "nominal_dt": cfg.nominal_dt,
            "observation": dict(zip(("range", "bearing"), np.asarray(params.obs_std).tolist())),
        },
    }
    if filt.needs_key:  # a particle filter
        settings.update(num_particles=o.num_particles, seed=o.seed)
    else:
        settings.update(blocks=list(filt.blocks))
    return ReplayResult(
        t=np.asarray(ep.t),
        pose=np.asarray(trace.pose),
        pose_cov=np.asarray(trace.pose_cov),
        nis=np.asarray(trace.info.nis),
        assoc=np.asarray(trace.info.assoc),
        map_mean=np.asarray(means),
        map_cov=np.asarray(covs),
        map_active=np.asarray(active),
        map_ids=np.asarray(ids),
        result=result_name(code),
        message=result_message(code),
        dropped_landmarks=dropped,
        compile_seconds=t1 - t0,
        seconds=t2 - t1,
        duration=float(ep.t[-1] - ep.t[0]) if len(ep.t) > 1 else 0.0,
        settings=settings,
        estimates=est,
        estimates_seconds=t3 - t2,
    )


def _setup(log, o: ReplayOptions, *, noise=None):
    """The log, filter, noise, epochs, key, initial pose and covariance and the resolved
    settings of a replay with options `o` (shared by `replay` and `tune_log`)."""
    import jax.numpy as jnp
    import jax.random as jr

    from .. import filters as F
    from ..data import Log, read_log

    if not isinstance(log, Log):
        log = read_log(log)
    if o.filter not in FILTERS:
        raise ValueError(f"replay: filter must be one of {FILTERS}, got {o.filter!r}")
    association = o.association
    if association not in ASSOCIATIONS:
        raise ValueError(f"replay: association must be one of {ASSOCIATIONS}, got {association!r}")
    if association == "known" and not log.has_ids:
        raise ValueError(
            "replay: association 'known' needs an `id` column in observations.csv "
            f"({log.folder or 'the log'} has none)"
        )
    cfg = log.config
    max_steps = _resolve(log, "max_steps", o.max_steps, None)
    ep = log.epochs(
        max_steps=max_steps, min_range=o.min_range, max_range=o.max_range, max_dt=o.max_dt
    )
    meas = ep.measurements
    id_table = None
    if association == "known":  # slot = id: ids with holes are mapped to dense slots
        meas, id_table = F.dense_ids(meas)
        ep = dataclasses.replace(ep, measurements=meas)
    capacity = o.capacity
    if capacity is None:
        if association == "known":
            need = int(max(int(np.max(np.asarray(meas.ids))) + 1, 1))  # slot = id
            capacity = max(need, int(cfg.filter.get("capacity", need)))
        else:
            capacity = int(cfg.filter.get("capacity", 400))
    ga = float(_resolve(log, "gate_accept", o.gate_accept, 4.0))
    gn = float(_resolve(log, "gate_new", o.gate_new, 25.0))
    motion, sensor = cfg.motion_model(), cfg.sensor()
    params = cfg.noise() if noise is None else noise
    kw = dict(association=association, gate_accept=ga, gate_new=gn)
    if F.FILTERS[o.filter].cls is F.EKFSLAM:
        blocks = o.blocks
        if isinstance(blocks, str) and blocks == "auto" and not _repays_blocks(meas, capacity):
            blocks = 0
        kw.update(update_mode=o.update, blocks=blocks)
    else:
        kw.update(num_particles=o.num_particles)
    filt = F.make_filter(o.filter, motion=motion, sensor=sensor, capacity=capacity, **kw)
    key = jr.key(o.seed) if filt.needs_key else None
    dtype = meas.controls.dtype
    pose0 = jnp.asarray(cfg.initial_pose, dtype)
    cov0 = jnp.asarray(cfg.initial_cov, dtype)
    settings = {"capacity": capacity, "gate_accept": ga, "gate_new": gn, "max_steps": max_steps}
    if id_table is not None:
        settings["id_table"] = id_table
    return log, filt, params, ep, key, pose0, cov0, settings


def _repays_blocks(meas, capacity: int) -> bool:
    """Whether leading blocks repay their compile time on this log: each block is one more
    copy of the epoch to compile (seconds), and the whole-state filtering it saves is worth
    that once the log has about 2e9 epoch x covariance entries (an estimate from the costs
    in docs/PERFORMANCE_HISTORY.md, on one CPU core)."""
    n = 3 + 2 * capacity
    return meas.num_epochs * n * n >= 2e9


def nis_statistics(res: ReplayResult, gate_accept: float) -> dict[str, Any]:
    """NIS of the updated observations: the mean (with what a consistent filter gives under the
    acceptance gate, ``E[chi2_2 | chi2_2 < gate]``), and the fraction of epochs whose summed NIS
    over their ``m`` updates lies inside the two-sided 95 % band of ``chi2_{2m}``
    (`fraction_nis_inside_band`) and inside that of the sum of ``m`` ``chi2_2`` values each
    below the gate (`fraction_nis_inside_gated_band`, `jaxslam.metrics.gated_chi2_sum_band`;
    nearest neighbour and JCBB accept an observation only below the gate, known association
    gates nothing and the two bands are the same)."""
    from ..metrics import chi2_ppf, gated_chi2_sum_band

    upd = res.assoc >= 0
    n = int(upd.sum())
    g = float(gate_accept)
    e = math.exp(-g / 2)
    expected = 2.0 - g * e / (1.0 - e) if g > 0 else float("nan")
    if n == 0:
        return {
            "nis_mean": None,
            "nis_mean_consistent_gated": expected,
            "updates": 0,
            "fraction_nis_inside_band": None,
            "fraction_nis_inside_gated_band": None,
        }
    m = upd.sum(axis=1)
    tot = np.where(upd, res.nis, 0.0).sum(axis=1)
    gated = res.settings.get("association") != "known"
    ks = [int(k) for k in np.unique(m[m > 0])]
    bands = {k: (chi2_ppf(0.025, 2 * k), chi2_ppf(0.975, 2 * k)) for k in ks}
    gbands = {k: gated_chi2_sum_band(k, 2, g if gated else math.inf) for k in ks}
    used = m > 0

    def inside(b):
        lo = np.array([b[int(k)][0] if k else 0.0 for k in m])
        hi = np.array([b[int(k)][1] if k else 0.0 for k in m])
        return float(np.mean(((tot >= lo) & (tot <= hi))[used]))

    return {
        "nis_mean": float(res.nis[upd].mean()),
        "nis_median": float(np.median(res.nis[upd])),
        "nis_mean_consistent_gated": expected,
        "updates": n,
        "fraction_nis_inside_band": inside(bands),
        "fraction_nis_inside_gated_band": inside(gbands),
    }


# -- output files -------------------------------------------------------------------------------


def write_map_csv(path: str, res: ReplayResult) -> None:
    act = np.nonzero(res.map_active)[0]
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write("id,x,y,var_x,cov_xy,var_y,true_id\n")
            for j in act:
                m, C, tid = res.map_mean[j], res.map_cov[j], int(res.map_ids[j])
                vals = (m[0], m[1], C[0, 0], C[0, 1], C[1, 1])
                fh.write(f"{j},{','.join(repr(float(v)) for v in vals)},{'' if tid < 0 else tid}\n")


def replay_job(
    log_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    options: ReplayOptions | None = None,
    *,
    plots: bool = True,
    config: str | os.PathLike | None = None,
    seconds: float | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """Replay a log folder with a SLAM filter and write the results (see the module docs).

    `options` and keyword `overrides` as `replay`; `plots=False` skips ``map.png`` and ``nis.png``; `config`: a
    ``log.json`` to use instead of the log's own (e.g. the one `tune_log` writes); `seconds`:
    replay only the first `seconds` of the log (`Log.head`).

    **Returns:** the summary (also written as ``summary.json``). ``summary["result"]`` is
    ``"successful"`` or the name of the failure (a `jaxslam.RESULTS` name such as
    ``"capacity_exceeded"``), ``summary["result_message"]`` what it means; the estimates are
    written either way.
    """
    from .._version import __version__
    from ..data import read_log, read_log_config

    log_dir, out_dir = os.fspath(log_dir), os.fspath(out_dir)
    log = read_log(log_dir)
    if config is not None:
        log = dataclasses.replace(log, config=read_log_config(config))
    if seconds is not None:
        log = log.head(seconds)
    res = replay(log, _options(options, overrides, "replay_job"))
    ga = res.settings["gate_accept"]
    nis = nis_statistics(res, ga)
    assoc = res.assoc
    summary: dict[str, Any] = {
        "jaxslam_version": __version__,
        "command": "replay",
        "log": os.path.abspath(log_dir),
        **res.settings,
        "result": res.result,
        "result_message": res.message,
        "seconds": res.seconds,
        "compile_seconds": res.compile_seconds,
        "estimates_seconds": res.estimates_seconds,
        "log_seconds": res.duration,
        "realtime_factor": res.duration / res.seconds if res.seconds > 0 else None,
        "landmarks": int(res.map_active.sum()),
        "landmarks_dropped": res.dropped_landmarks,
        **nis,
        "observations": int((assoc != -3).sum()),
        "new": int((assoc == -1).sum()),
        "discarded": int((assoc == -2).sum()),
    }
    ev = None
    if log.groundtruth is not None or log.landmarks is not None:
        act = res.map_active.astype(bool)
        ev = evaluate_log(res.estimates, log, map_xy=res.map_mean[act], map_ids=res.map_ids[act])
    summary.update(short_summary(ev.report if ev is not None else {}))
    summary["estimate_rows"] = int(len(res.estimates.t))
    os.makedirs(out_dir, exist_ok=True)
    write_tum(os.path.join(out_dir, "trajectory.tum"), res.estimates.t, res.estimates.pose)
    res.estimates.save(
        os.path.join(out_dir, "estimates.npz"),
        control_std=np.asarray(log.config.control_std, float),
        obs_std=np.asarray(log.config.obs_std, float),
    )
    write_map_csv(os.path.join(out_dir, "map.csv"), res)
    if ev is not None:
        title = f"{summary['filter']} / {summary['association']}"
        write_evaluation(out_dir, ev, plots=plots, title=title)
    write_json(os.path.join(out_dir, "summary.json"), summary)
    if plots:
        gt_in_map = None
        if ev is not None and len(ev.t):
            a = ev.report["alignment"]
            c, s_ = math.cos(a["theta"]), math.sin(a["theta"])
            # ground truth in the map frame: the inverse of the estimate -> truth alignment
            d = log.groundtruth[:, :2] - np.array([a["tx"], a["ty"]])
            gt_in_map = d @ np.array([[c, -s_], [s_, c]])
        _plot_map(out_dir, log, res, gt_in_map, summary)
        from .. import plot

        plot.update_nis(
            os.path.join(out_dir, "nis.png"),
            res.t,
            res.nis,
            res.assoc >= 0,
            gate=ga,
            expected=nis["nis_mean_consistent_gated"],
        )
    return summary


def _plot_map(out_dir, log, res, gt_aligned, summary):
    from .. import plot

    name = log.config.meta.get("name", "")
    label = "GPS (aligned)" if name == "victoria_park" else "ground truth (aligned)"
    plot.slam_map(
        os.path.join(out_dir, "map.png"),
        true_landmarks=log.landmarks,
        est_means=res.map_mean,
        est_covs=res.map_cov,
        est_active=res.map_active,
        est_path=res.estimates.pose[:, :2],
        extra_path=gt_aligned,
        extra_label=label,
        title=(
            f"{summary['filter']} / {summary['association']}: {summary['landmarks']} landmarks, "
            f"ATE {summary['ate_vs_groundtruth']:.2f} m"
            if summary.get("ate_vs_groundtruth") is not None
            else f"{summary['filter']} / {summary['association']}: {summary['landmarks']} landmarks"
        ),
    )


def convert_victoria_park(data_dir: str | os.PathLike, out_dir: str | os.PathLike) -> dict:
    """Convert the ACFR Victoria Park files in `data_dir` to a generic log folder `out_dir`
    (`jaxslam.data.victoria_park_log`); returns `jaxslam.data.validate_log` of the result."""
    from ..data import validate_log, victoria_park_log, write_log

    write_log(out_dir, victoria_park_log(data_dir))
    return validate_log(out_dir)
