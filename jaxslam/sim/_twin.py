"""A simulated twin of a real log: the log's course, scan times and sensor, a map and a noise
(`Twin`); `jaxslam.jobs.twin.log_twin` builds one from a log."""

from __future__ import annotations

import functools
import hashlib
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .._measurements import Measurements
from .._misc import wrap_angle
from .._xla import SIMULATOR_COMPILER_OPTIONS
from ..models import AbstractObservationModel, NoiseParams
from ._simulate import SimData, Truth


class Twin(eqx.Module):
    """A simulated world with a real log's shape: the same epochs (one per scan, the control
    steps between them with their actual lengths), a true course, a map and the log's sensor.
    A Monte Carlo study runs on it as on a `Scenario` (`jaxslam.montecarlo`,
    `jaxslam.simulate`).

    Each replica's controls are the true ones plus one noise sample per control of the log
    (`row`: the steps a scan splits share their control's error, as a real control's error
    persists while it is held), at the filter's convention (`control_scale`: the sigmas are
    per ``nominal_dt``, so a control held for ``T`` seconds gets them times
    ``sqrt(nominal_dt / T)``, `jaxslam.models.WhiteControlNoise`, and the pose covariance it
    adds is the filter's to first order); at each scan every landmark within the sensor's
    range limits and field of view is observed through `sensor` with noise ``N(0, R)``.

    - `controls` ``(K, S, c)``, `dt` ``(K, S)``: the true controls and step lengths (``dt = 0``
      padding); `row` ``(K, S)``: the control each step holds (``-1`` padding);
      `control_scale` ``(K, S)``: the factor on the control sigmas of each step;
    - `poses` ``(K, 3)``: the true pose at each epoch; `start` ``(3,)``: the start pose;
    - `t` ``(K,)``: epoch times (s); `is_scan` ``(K,)``: False for prediction-only epochs;
    - `landmarks` ``(n, 2)``: the true map; `sensor`: the observation model;
    - `true_noise`: the replicas' noise (`noise`);
    - `min_range`, `max_range`, `half_fov`: what the sensor sees; `max_obs`: observation slots;
      `source`: where the twin came from (a dict, for the study's record); `step_start`
      ``(K, S)``: the log's time of each step (NaN for padding), to write a replica as a log.
    """

    controls: Float[Array, "K S c"]
    dt: Float[Array, "K S"]
    row: Int[Array, "K S"]
    control_scale: Float[Array, "K S"]
    poses: Float[Array, "K 3"]
    start: Float[Array, " 3"]
    t: Float[Array, " K"]
    is_scan: Bool[Array, " K"]
    landmarks: Float[Array, "n 2"]
    sensor: AbstractObservationModel
    true_noise: NoiseParams
    min_range: float = eqx.field(static=True)
    max_range: float = eqx.field(static=True)
    half_fov: float = eqx.field(static=True)
    max_obs: int = eqx.field(static=True)
    source: tuple = eqx.field(static=True, default=())
    step_start: Float[Array, "K S"] | None = None

    @classmethod
    def create(
        cls,
        *,
        controls,
        dt,
        row,
        control_scale,
        poses,
        start,
        t,
        is_scan,
        landmarks,
        sensor: AbstractObservationModel,
        noise: NoiseParams,
        min_range: float,
        max_range: float,
        half_fov: float,
        source: dict[str, Any] | None = None,
        step_start=None,
    ) -> Twin:
        """A twin from numpy arrays (shapes as the class says); the observation slots are the
        most landmarks in view at a scan."""
        lm = np.asarray(landmarks, dtype=float).reshape(-1, 2)
        if lm.shape[0] == 0:
            raise ValueError("Twin: the map has no landmarks")
        if not np.all(np.isfinite(lm)):
            raise ValueError("Twin: the map's landmarks must be finite")
        poses = np.asarray(poses, dtype=float)
        if not np.all(np.isfinite(poses)):
            raise ValueError("Twin: the course is not finite (the log's controls diverge)")
        is_scan = np.asarray(is_scan, dtype=bool)
        vis = _visible(jnp.asarray(poses), jnp.asarray(lm), min_range, max_range, half_fov)
        vis = np.asarray(vis) & is_scan[:, None]
        if not vis.any():
            raise ValueError(
                "Twin: no landmark of the map is ever in the sensor's range and field of view "
                "along the course"
            )
        return cls(
            controls=jnp.asarray(controls),
            dt=jnp.asarray(dt),
            row=jnp.asarray(row, dtype=jnp.int32),
            control_scale=jnp.asarray(control_scale),
            poses=jnp.asarray(poses),
            start=jnp.asarray(start, dtype=float),
            t=jnp.asarray(t, dtype=float),
            is_scan=jnp.asarray(is_scan),
            landmarks=jnp.asarray(lm),
            sensor=sensor,
            true_noise=noise,
            min_range=float(min_range),
            max_range=float(max_range),
            half_fov=float(half_fov),
            max_obs=max(int(vis.sum(axis=1).max()), 1),
            source=tuple(sorted((source or {}).items())),
            step_start=None if step_start is None else jnp.asarray(step_start, dtype=float),
        )

    # -- what a Monte Carlo study reads (as of a `Scenario`) ----------------------------------
    @property
    def num_epochs(self) -> int:
        return int(self.t.shape[0])

    @property
    def num_landmarks(self) -> int:
        return int(self.landmarks.shape[0])

    @property
    def steps_per_epoch(self) -> int:
        return int(self.dt.shape[1])

    @property
    def epoch_times(self) -> np.ndarray:
        return np.asarray(self.t)

    @property
    def epoch_poses(self) -> np.ndarray:
        return np.asarray(self.poses)

    @property
    def start_pose(self) -> Float[Array, " 3"]:
        return self.start

    @property
    def start_cov(self) -> np.ndarray:
        """The filters start at the course's start, known exactly."""
        return np.zeros((3, 3))

    def noise(self) -> NoiseParams:
        return self.true_noise

    @property
    def config(self) -> dict[str, Any]:
        """Where the twin came from, its sizes and a digest of its arrays (JSON)."""
        h = hashlib.sha256()
        for a in (self.controls, self.dt, self.poses, self.t, self.landmarks):
            h.update(np.asarray(a).tobytes())
        return {
            "twin_of": dict(self.source),
            "epochs": self.num_epochs,
            "scans": int(np.asarray(self.is_scan).sum()),
            "landmarks": self.num_landmarks,
            "duration_s": float(self.t[-1] - self.t[0]),
            "min_range": self.min_range,
            "max_range": self.max_range,
            "half_fov_deg": float(np.degrees(self.half_fov)),
            "noise_std": {
                "control": np.asarray(self.true_noise.control_std).tolist(),
                "obs": np.asarray(self.true_noise.obs_std).tolist(),
            },
            "digest": h.hexdigest()[:16],
        }

    def simulate(self, key: PRNGKeyArray, noise: NoiseParams | None = None) -> SimData:
        """One replica (its observations at epoch ``k`` from ``jax.random.fold_in(key, k)``,
        the error of control ``i`` from a key of its own)."""
        noise = self.true_noise if noise is None else noise
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((key, self, noise)))
        return (_simulate_nested if traced else _simulate_compiled)(key, self, noise)


def _visible(poses, landmarks, lo, hi, half_fov):
    d = landmarks[None] - poses[:, None, :2]
    r2 = jnp.sum(d * d, axis=-1)
    bearing = wrap_angle(jnp.arctan2(d[..., 1], d[..., 0]) - poses[:, None, 2])
    return (r2 >= lo * lo) & (r2 <= hi * hi) & (jnp.abs(bearing) <= half_fov)


_ROW_STREAM = 0x7311  # the fold-in of a replica's key that its controls' errors use


def _twin_epoch(key, k, twin: Twin, noise: NoiseParams) -> SimData:
    k_z = jr.fold_in(key, k)
    k_rows = jr.fold_in(key, _ROW_STREAM)
    u_true, scale = twin.controls[k], twin.control_scale[k]
    dtype = u_true.dtype
    c = u_true.shape[-1]
    # One error per control of the log: a step's key is its control's (row's), so the steps
    # of one control, in this epoch or the next, share it.
    eps = jax.vmap(lambda r: jr.normal(jr.fold_in(k_rows, jnp.maximum(r, 0)), (c,), dtype))(
        twin.row[k]
    )
    u = u_true + eps * noise.control_std * scale[:, None]
    pose = twin.poses[k]
    vis = _visible(pose[None], twin.landmarks, twin.min_range, twin.max_range, twin.half_fov)[0]
    vis = vis & twin.is_scan[k]
    (ids,) = jnp.nonzero(vis, size=twin.max_obs, fill_value=-1)
    valid = ids >= 0
    z_true = jax.vmap(twin.sensor, (None, 0))(pose, twin.landmarks[jnp.maximum(ids, 0)])
    z = z_true + jr.normal(k_z, z_true.shape, dtype) * noise.obs_std
    z = z.at[:, 1].set(wrap_angle(z[:, 1]))
    z = jnp.where(valid[:, None], z, 0.0)
    meas = Measurements(u, twin.dt[k], z, valid, ids.astype(jnp.int32), jnp.zeros((), dtype))
    return SimData(meas, Truth(pose, twin.t[k]))


def _simulate_twin(key, twin, noise):
    ks = jnp.arange(twin.num_epochs)
    return jax.vmap(_twin_epoch, (None, 0, None, None))(key, ks, twin, noise)


_simulate_compiled = functools.partial(eqx.filter_jit, compiler_options=SIMULATOR_COMPILER_OPTIONS)(
    _simulate_twin
)
_simulate_nested = eqx.filter_jit(_simulate_twin)
