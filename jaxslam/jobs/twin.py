"""Twins of a real log: simulated replicas of its run, filtered as `replay` filters the log.

`log_twin` builds the `jaxslam.sim.Twin` of a log; `jaxslam montecarlo --from-log LOG` runs a
Monte Carlo study on it (`jaxslam.jobs.montecarlo.montecarlo_job`) and sets the replicas'
statistics beside the real log's replay.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from .replay import ReplayOptions, _options, _setup, replay


@dataclasses.dataclass(frozen=True)
class LogTwin:
    """What `log_twin` built: the `twin`, the `filter` and noise `params` a replay of the log
    uses (`jaxslam.jobs.replay.replay`), where the map came from (``"landmarks.csv"`` or
    ``"replay"``) and, where the map came from a replay, that `replayed` `ReplayResult`."""

    twin: Any
    filter: Any
    params: Any
    map_source: str
    replayed: Any = None


def log_twin(
    log,
    options: ReplayOptions | None = None,
    *,
    noise=None,
    true_noise=None,
    landmarks=None,
    **overrides: Any,
) -> LogTwin:
    """The simulated twin of a log (a `jaxslam.data.Log` or a log folder).

    - The course: the log's controls taken as true, driven by the replay's motion model (its
      calibration included) from the log's initial pose over the replay's epochs, so a
      noise-free replica is the log's dead reckoning.
    - The map: `landmarks` ``(n, 2)``, else the log's ``landmarks.csv``, else the map a replay
      of the log makes, anchored to the course: each landmark the replay re-observed is put
      where the replay first re-observed it relative to the vehicle (its estimate in the
      frame of the replay's pose then, carried to the course's pose then), so the twin sees
      it from where the real vehicle saw it, though the course (dead reckoning) drifts away
      from the replay's path.
    - The sensor: the replay's observation model, within the log's range limits (the sensor's
      and the replay's; never nearer than six range sigmas, as a landmark may lie on the
      twin's course where map and controls disagree) and field of view, observed at the log's
      scan times (after the start pose's time: a scan before any step has no pose
      uncertainty to test).
    - The noise: the replicas' `true_noise` (default: the filter's, `noise` or the log's
      ``log.json``; a tuned ``log.json`` is read as a log's config).

    `options` and keyword `overrides` are `replay`'s (filter, association, capacity, gates);
    the returned filter is the one `replay` would run.
    """
    import jax
    import jax.numpy as jnp

    from ..data import Log, read_log
    from ..sim import Twin

    o = _options(options, overrides, "log_twin")
    if not isinstance(log, Log):
        log = read_log(log)
    log, filt, params, ep, _, pose0, _, _ = _setup(log, o, noise=noise)
    cfg, meas = log.config, ep.measurements
    replayed = None
    if landmarks is not None:
        lm, source = np.asarray(landmarks, dtype=float), "given"
    elif log.landmarks is not None:
        lm, source = np.asarray(log.landmarks, dtype=float), "landmarks.csv"
    else:
        replayed = replay(log, o, noise=noise)
        source = "replay"

    motion = filt.motion
    # Scans at the start pose's time, before any step, have no pose uncertainty to test (the
    # filter knows its pose exactly there, and its NEES is 0/0): the twin begins after them.
    k0 = int(np.argmax(np.asarray(meas.dt).sum(axis=1) > 0))
    ep = dataclasses.replace(
        ep,
        measurements=jax.tree.map(lambda a: a[k0:], meas),
        t=np.asarray(ep.t)[k0:],
        is_scan=np.asarray(ep.is_scan)[k0:],
        step_start=np.asarray(ep.step_start)[k0:],
    )
    meas = ep.measurements
    controls, dt = jnp.asarray(meas.controls), jnp.asarray(meas.dt)

    def step(pose, u_dt):
        u, h = u_dt
        return motion(pose, u, h), None

    def epoch(pose, u_dt):
        pose, _ = jax.lax.scan(step, pose, u_dt)
        return pose, pose

    _, poses = jax.jit(lambda p0, u, h: jax.lax.scan(epoch, p0, (u, h)))(pose0, controls, dt)
    if replayed is not None:
        lm = _anchored_map(replayed, np.asarray(poses), k0)
    # Each step's control (the log's row): its error is drawn once, for the time it is held.
    d = np.asarray(dt)
    real = d > 0
    row = np.full(d.shape, -1, dtype=np.int64)
    row[real] = np.searchsorted(log.control_t, np.asarray(ep.step_start)[real], side="right") - 1
    held = np.bincount(row[real], weights=d[real], minlength=len(log.control_t))
    held_of_step = np.where(real, held[np.maximum(row, 0)], 0.0)
    scale_of = getattr(motion, "noise_scale", None)
    scale = (
        np.asarray(jax.vmap(jax.vmap(scale_of))(jnp.asarray(held_of_step)))
        if scale_of is not None
        else real * 1.0
    )
    filt_section = cfg.filter
    o_lo = o.min_range if o.min_range is not None else filt_section.get("min_range", 0.0)
    o_hi = o.max_range if o.max_range is not None else filt_section.get("max_range", math.inf)
    # A landmark on the twin's course (its map and course come from different sources) is not
    # seen nearer than six range sigmas, so that no simulated range is negative.
    clearance = 6 * float(
        np.asarray(params.obs_std if true_noise is None else true_noise.obs_std)[0]
    )
    lo = max(cfg.min_range, float(o_lo), clearance)
    hi = min(cfg.max_range, float(o_hi))
    twin = Twin.create(
        controls=np.asarray(controls),
        dt=d,
        row=row,
        control_scale=scale,
        poses=np.asarray(poses),
        start=np.asarray(pose0),
        t=np.asarray(ep.t),
        is_scan=np.asarray(ep.is_scan),
        landmarks=lm,
        sensor=filt.sensor,
        noise=params if true_noise is None else true_noise,
        min_range=lo,
        max_range=hi,
        half_fov=cfg.half_fov,
        source={"log": str(log.folder or ""), "map": source, "filter": o.filter},
        step_start=ep.step_start,
    )
    return LogTwin(twin, filt, params, source, replayed)


def _anchored_map(replayed, course: np.ndarray, k0: int) -> np.ndarray:
    """The replay's landmarks carried from its path to the twin's `course` (epochs from
    `k0`), each at the epoch of its first re-observation (`log_twin`)."""
    from .._misc import wrap_angle

    assoc = np.asarray(replayed.assoc)[k0:]
    active = np.nonzero(np.asarray(replayed.map_active, dtype=bool))[0]
    K = assoc.shape[0]
    seen = assoc[:, :, None] == active[None, None, :]  # (K, M, n)
    anywhere = seen.any(axis=(0, 1))
    first = np.argmax(seen.any(axis=1), axis=0)  # (n,) the first epoch it is re-observed
    j, k = active[anywhere], first[anywhere]
    if len(j) == 0:
        raise ValueError("log_twin: the replay re-observed no landmark: no map to anchor")
    est = np.asarray(replayed.pose)[k0:][:K]
    m = np.asarray(replayed.map_mean)[j]
    d = m - est[k, :2]
    c, s = np.cos(est[k, 2]), np.sin(est[k, 2])
    rel = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    a = np.asarray(wrap_angle(course[k, 2]))
    ca, sa = np.cos(a), np.sin(a)
    return course[k, :2] + np.stack(
        [ca * rel[:, 0] - sa * rel[:, 1], sa * rel[:, 0] + ca * rel[:, 1]], 1
    )


def replica_log(log, twin, sim):
    """One replica of a twin (`jaxslam.simulate(key, twin)`) as a log: `log`'s config, the
    replica's controls (one row per step, at the log's step times), its observations at the
    scan times (with the map's ids), the twin's course as ground truth and its map as
    ``landmarks.csv``. Replaying it gives the estimates the in-memory replica gives."""
    import dataclasses as dc

    import jax

    from ..data import Log, read_log
    from ..data._simlog import scan_rows

    if not isinstance(log, Log):
        log = read_log(log)
    if twin.step_start is None:
        raise ValueError("replica_log: the twin has no step times (build it with log_twin)")
    meas = sim.measurements
    dt = np.asarray(meas.dt, dtype=float)
    keep = dt > 0
    starts = np.asarray(twin.step_start)[keep]
    controls = np.asarray(meas.controls, dtype=float)[keep]
    scans = np.asarray(twin.is_scan)
    t = np.asarray(twin.t, dtype=float)
    at_scans = jax.tree.map(lambda a: np.asarray(a)[scans], meas)
    obs_t, obs, obs_ids = scan_rows(t[scans], at_scans, bearing_offset=log.config.bearing_offset)
    lm = np.asarray(twin.landmarks, dtype=float)
    return Log(
        config=dc.replace(log.config, meta={**log.config.meta, "source": "jaxslam twin replica"}),
        control_t=starts,
        controls=controls,
        obs_t=obs_t,
        obs=obs,
        obs_ids=obs_ids,
        groundtruth_t=t[scans],
        groundtruth=np.asarray(twin.poses, dtype=float)[scans],
        landmarks=lm,
        landmark_ids=np.arange(len(lm)),
    )


def real_log_statistics(log, result) -> dict[str, Any]:
    """What a replay of the real log measured, for the side-by-side with its twin: the
    evaluation's ATE against the ground truth (`jaxslam.evaluation.evaluate_log`: rigid
    alignment at the fixes), the NIS of the updates and their count, the landmarks mapped and
    the result."""
    from ..evaluation import evaluate_log, short_summary

    upd = np.asarray(result.assoc) >= 0
    nis = np.asarray(result.nis)[upd]
    out = {
        "result": result.result,
        "landmarks": int(np.asarray(result.map_active).sum()),
        "updates": int(upd.sum()),
        "nis_mean": float(nis.mean()) if nis.size else None,
        "duration_s": float(result.duration),
    }
    if log.groundtruth is not None or log.landmarks is not None:
        act = np.asarray(result.map_active, dtype=bool)
        ev = evaluate_log(
            result.estimates, log, map_xy=result.map_mean[act], map_ids=result.map_ids[act]
        )
        out.update(short_summary(ev.report))
    return out


def twin_job(
    out,
    log_dir,
    options: ReplayOptions | None = None,
    *,
    runs: int,
    seed: int,
    config=None,
    chunk_size: int | None = None,
    checkpoint=None,
    resume: bool = False,
    overwrite: bool = False,
    progress=None,
    **overrides: Any,
):
    """A Monte Carlo study on the twin of a log (`log_twin`), beside a replay of the real log:
    `jaxslam.jobs.montecarlo.montecarlo_job`'s outputs, whose ``summary.json`` also holds
    ``twin`` (where the twin came from, its sizes and noise) and ``real_log``
    (`real_log_statistics`). `config`: a ``log.json`` to use instead of the log's own (e.g.
    a tuned one: its noise is the filter's and the replicas').

    **Returns:** ``(summary, MonteCarloResult)``."""
    from ..data import read_log, read_log_config
    from .montecarlo import montecarlo_job

    o = _options(options, overrides, "twin_job")
    log = read_log(log_dir)
    if config is not None:
        log = dataclasses.replace(log, config=read_log_config(config))
    lt = log_twin(log, o)
    real = lt.replayed if lt.replayed is not None else replay(log, o)
    describe = {
        "from_log": str(log_dir),
        "log_config": None if config is None else str(config),
        "filter": o.filter,
        "association": o.association,
        "capacity": lt.filter.capacity,
    }
    return montecarlo_job(
        out,
        lt.filter,
        lt.params,
        lt.twin,
        runs=runs,
        seed=seed,
        describe=describe,
        chunk_size=chunk_size,
        checkpoint=checkpoint,
        resume=resume,
        overwrite=overwrite,
        progress=progress,
        extra={"twin": lt.twin.config, "real_log": real_log_statistics(log, real)},
    )
