"""The generic log of a simulated run (`jaxslam.simulate` output as a `Log`)."""

from __future__ import annotations

import math

import numpy as np

from ..filters._association import scenario_defaults
from ._log import Log
from ._log_config import LogConfig


def simulation_log(scenario, sim, *, with_ids: bool = True) -> Log:
    """The generic log of one simulated run (`jaxslam.simulate` output, no batch axis): the
    scenario's motion model, sensor and noise (control sigmas per ``scenario.dt``), its start pose,
    the noisy controls at their step times, every epoch's observations (with the true ids if
    `with_ids`; an epoch without any is written as an empty scan), the true poses as ground truth
    and the true landmarks; the recommended filter settings are the scenario's gates and twice
    as many landmark slots as landmarks (room for spurious nearest-neighbour landmarks)."""
    p = scenario.params
    meas, truth = sim.measurements, sim.truth
    motion, motion_params = scenario.motion_spec
    cfg = LogConfig(
        motion=motion,
        motion_params=motion_params,
        nominal_dt=float(p["dt"]),
        control_std=(float(p["sigma_v"]), math.radians(p["sigma_steer_deg"])),
        obs_std=(float(p["sigma_range"]), math.radians(p["sigma_bearing_deg"])),
        max_range=float(p["max_range"]),
        half_fov=math.radians(p["half_fov_deg"]),
        min_range=float(p["min_range"]),
        initial_pose=tuple(float(v) for v in p["start_pose"]),
        initial_time=0.0,
        filter={
            # room for spurious NN landmarks (and false alarms): `from_scenario`'s default
            "capacity": scenario_defaults(scenario, None, {}),
            "gate_accept": float(p["gate_accept"]),
            "gate_new": float(p["gate_new"]),
        },
        meta={"source": "jaxslam.simulate"},
    )
    dt = np.asarray(meas.dt, dtype=float)
    controls = np.asarray(meas.controls, dtype=float).reshape(-1, 2)
    t_epoch = np.asarray(truth.t, dtype=float)
    # step start times, accumulated from each epoch's start (no drift over the run)
    t_prev = np.concatenate([[0.0], t_epoch[:-1]])
    within = np.concatenate([np.zeros((dt.shape[0], 1)), np.cumsum(dt, axis=1)[:, :-1]], axis=1)
    t_steps = (t_prev[:, None] + within).ravel()
    keep = dt.ravel() > 0
    obs_t, obs, obs_ids = scan_rows(t_epoch, meas)
    lm = np.asarray(scenario.landmarks, dtype=float)
    return Log(
        config=cfg,
        control_t=t_steps[keep],
        controls=controls[keep],
        obs_t=obs_t,
        obs=obs,
        obs_ids=obs_ids if with_ids else None,
        groundtruth_t=t_epoch,
        groundtruth=np.asarray(truth.pose, dtype=float),
        landmarks=lm,
        landmark_ids=np.arange(len(lm)),
    )


def scan_rows(t, meas, *, bearing_offset: float = 0.0):
    """The observation rows of a log (``obs_t``, ``obs``, ``obs_ids``) from epochs of
    `Measurements` at times `t`: one row per valid observation, a NaN row for a scan without
    any; bearings in the file's convention (plus `bearing_offset`)."""
    valid, z, ids = np.asarray(meas.valid), np.asarray(meas.z, dtype=float), np.asarray(meas.ids)
    obs_t, obs, obs_ids = [], [], []
    for k in range(len(t)):
        sel = np.nonzero(valid[k])[0]
        if len(sel) == 0:
            obs_t.append(t[k])
            obs.append([math.nan, math.nan])
            obs_ids.append(-1)
            continue
        obs_t.extend([t[k]] * len(sel))
        obs.extend((z[k, sel] + [0.0, bearing_offset]).tolist())
        obs_ids.extend(ids[k, sel].tolist())
    return np.asarray(obs_t), np.asarray(obs, dtype=float), np.asarray(obs_ids, dtype=np.int64)
