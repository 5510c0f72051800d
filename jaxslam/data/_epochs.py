"""Replay preprocessing: a log's control and observation streams merged by time into the
padded filter epochs (`Measurements`) with the actual length of every step."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ..sim import Measurements
from ._log import Log, _start_time, _where


@dataclasses.dataclass(frozen=True)
class LogEpochs:
    """A log merged by time into filter epochs.

    - `measurements`: padded `Measurements` (``K`` epochs of ``S`` steps and ``M`` slots);
    - `t` ``(K,)``: the time of each epoch (its scan, or the end of its steps);
    - `is_scan` ``(K,)``: False for prediction-only epochs inserted by ``max_steps``;
    - `dropped_obs`: observations left out by the range limits (not used);
    - `step_start`, `step_end` ``(K, S)``: the time span of each control step (NaN for the
      ``dt = 0`` padding), so that a per-step estimate can be placed in time;
    - `t0`: the time of the initial pose.
    """

    measurements: Measurements
    t: np.ndarray
    is_scan: np.ndarray
    dropped_obs: int
    step_start: np.ndarray | None = None
    step_end: np.ndarray | None = None
    t0: float | None = None


MAX_DT = 60.0
"""The longest control step (s) `log_epochs` accepts by default: a longer one is a gap in the
log (a lost stream, a wrong time unit) that a filter would bridge with one huge prediction."""


def log_epochs(
    log: Log,
    *,
    max_steps: int | None = None,
    min_range: float | None = None,
    max_range: float | None = None,
    max_dt: float | None = None,
    time_tol: float = 1e-9,
) -> LogEpochs:
    """Merge a log's streams by time into padded `Measurements`.

    Every scan time is one epoch. Its steps are the pieces of the piecewise-constant control
    signal since the previous scan (or the start): a new piece begins at every control time, and
    the last one is cut at the scan time, so the filter predicts with the actual ``dt`` to each
    scan. Before the first control the vehicle does not move. Pieces no longer than
    `time_tol` seconds (timestamp round-off) are dropped. Epochs are padded to the largest number
    of steps ``S`` with ``dt = 0`` steps (exact no-ops for the EKF with the library's models and
    `WhiteControlNoise`) and to the largest number of observations ``M`` with ``valid = False``.

    `max_steps` bounds ``S``: a longer interval is split, its earlier chunks becoming epochs
    without observations. Bearings are shifted by ``-bearing_offset`` and wrapped. Only
    observations with ``min_range <= range <= max_range`` are used (default: the log's
    ``filter`` section, else all; the others are counted in `LogEpochs.dropped_obs`). ``ids``
    are the known ids (``-1`` where unknown) and ``heading`` is 0 (no heading sensor).

    A control step longer than `max_dt` seconds (default: the log's ``filter.max_dt``, else
    `MAX_DT`, 60 s) is refused, naming the interval: it is a gap in the log, not a step.
    """
    cfg = log.config
    if max_steps is not None and (
        isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1
    ):
        raise ValueError(f"log_epochs: max_steps must be a positive integer, got {max_steps!r}")
    lo = float(cfg.filter.get("min_range", 0.0) if min_range is None else min_range)
    hi = float(cfg.filter.get("max_range", math.inf) if max_range is None else max_range)
    if not (lo >= 0 and hi > 0 and lo < hi) or math.isnan(lo) or math.isnan(hi):
        raise ValueError(
            f"log_epochs: the range limits must satisfy 0 <= min_range < max_range, got "
            f"min_range={lo!r}, max_range={hi!r} (every observation would be dropped)"
        )
    max_dt = float(cfg.filter.get("max_dt", MAX_DT) if max_dt is None else max_dt)
    if not max_dt > 0:
        raise ValueError(f"log_epochs: max_dt must be > 0 seconds, got {max_dt!r}")
    ct = np.asarray(log.control_t, dtype=float)
    cu = np.asarray(log.controls, dtype=float)
    obs_t = np.asarray(log.obs_t, dtype=float)
    scans = np.unique(obs_t)
    K0 = len(scans)
    t0 = _start_time(log)
    if scans[0] < t0 - time_tol:
        raise ValueError(
            f"{_where(log, 'observations.csv')}: the first scan (t={scans[0]!r}) is before the "
            f"initial pose time {t0!r}"
        )
    t_end = scans[-1]
    inner = ct[(ct > t0) & (ct < t_end)]
    bps = np.unique(np.concatenate([[t0], inner, scans[scans > t0]]))
    starts, ends = bps[:-1], bps[1:]
    ci = np.searchsorted(ct, starts, side="right") - 1  # the control holding over each piece
    dt = ends - starts
    keep = (ci >= 0) & (dt > time_tol)
    starts, ends, dt, ci = starts[keep], ends[keep], dt[keep], ci[keep]
    if np.any(dt > max_dt):
        i = int(np.argmax(dt > max_dt))
        raise ValueError(
            f"{_where(log, 'controls.csv')}: a control step of {dt[i]!r} s, from t={starts[i]!r} "
            f"to t={ends[i]!r}, is longer than max_dt = {max_dt!r} s (a gap in the log: the "
            "filter would predict over it in one step); raise filter.max_dt in log.json "
            "(replay --max-dt) if it is real"
        )
    scan_of = np.searchsorted(scans, ends, side="left")  # the first scan at or after the end
    counts = np.bincount(scan_of, minlength=K0)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(dt)) - first[scan_of]
    if max_steps is None:
        S = max(int(counts.max(initial=0)), 1)
        chunks = np.ones(K0, dtype=np.int64)
    else:
        S = int(max_steps)
        chunks = np.maximum(1, -(-counts // S))
    offset = np.concatenate([[0], np.cumsum(chunks)[:-1]])
    K = int(chunks.sum())
    epoch_of_step = offset[scan_of] + rank // S
    slot_of_step = rank % S
    c = cu.shape[1]
    dtype = jnp.zeros(()).dtype  # JAX's default float (float64 under x64)
    controls = np.zeros((K, S, c))
    dts = np.zeros((K, S))
    controls[epoch_of_step, slot_of_step] = cu[ci]
    dts[epoch_of_step, slot_of_step] = dt
    step_start = np.full((K, S), np.nan)
    step_end = np.full((K, S), np.nan)
    step_start[epoch_of_step, slot_of_step] = starts
    step_end[epoch_of_step, slot_of_step] = ends
    times = np.zeros(K)
    is_scan = np.zeros(K, dtype=bool)
    last = offset + chunks - 1
    times[last] = scans
    is_scan[last] = True
    if K > K0:  # inserted epochs end at their last step
        inserted = ~is_scan
        end_of = np.full(K, -np.inf)
        np.maximum.at(end_of, epoch_of_step, ends)
        times[inserted] = end_of[inserted]

    # Observations.
    z = np.asarray(log.obs, dtype=float)
    real = ~np.isnan(z[:, 0])
    bearing = np.where(real, z[:, 1] - cfg.bearing_offset, 0.0)
    out = (bearing < -np.pi) | (bearing >= np.pi)  # wrap, leaving in-range values untouched
    bearing = np.where(out, (bearing + np.pi) % (2 * np.pi) - np.pi, bearing)
    ok = real & (z[:, 0] >= lo) & (z[:, 0] <= hi)
    dropped = int(np.sum(real & ~ok))
    scan_idx = np.searchsorted(scans, obs_t[ok])
    ep = last[scan_idx]
    per = np.bincount(ep, minlength=K)
    M = max(int(per.max(initial=0)), 1)
    start_of = np.concatenate([[0], np.cumsum(per)[:-1]])
    order = np.argsort(ep, kind="stable")
    ep_sorted = ep[order]
    slot = np.empty(len(ep), dtype=np.int64)
    slot[order] = np.arange(len(ep)) - start_of[ep_sorted]
    zz = np.zeros((K, M, 2))
    valid = np.zeros((K, M), dtype=bool)
    ids = np.full((K, M), -1, dtype=np.int32)
    zz[ep, slot, 0] = z[ok, 0]
    zz[ep, slot, 1] = bearing[ok]
    valid[ep, slot] = True
    if log.obs_ids is not None:
        ids[ep, slot] = np.asarray(log.obs_ids)[ok]
    meas = Measurements(
        controls=jnp.asarray(controls, dtype),
        dt=jnp.asarray(dts, dtype),
        z=jnp.asarray(zz, dtype),
        valid=jnp.asarray(valid),
        ids=jnp.asarray(ids),
        heading=jnp.zeros(K, dtype),
    )
    return LogEpochs(
        measurements=meas,
        t=times,
        is_scan=is_scan,
        dropped_obs=dropped,
        step_start=step_start,
        step_end=step_end,
        t0=float(t0),
    )
