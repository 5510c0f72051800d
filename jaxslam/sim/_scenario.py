"""The simulated world: landmarks, a waypoint course and the reference simulator's parameters."""

from __future__ import annotations

import math
import os
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._misc import wrap_angle
from .._text import read_json_object
from ..models import Bicycle, NoiseParams, RangeBearing

# Every tunable parameter of the reference simulator (Bailey & Nieto's EKF-SLAM and FastSLAM simulators) with its default.
# Angles are given in degrees here (as in the reference's configuration file) and converted once.
DEFAULTS: dict[str, Any] = {
    "speed": 3.0,  # m/s
    "max_steer_deg": 30.0,
    "max_steer_rate_deg": 20.0,  # deg/s
    "wheelbase": 4.0,  # m
    "dt": 0.025,  # s (40 Hz)
    "obs_every": 8,  # control steps per observation (0.2 s)
    "sigma_v": 0.3,  # m/s, per step
    "sigma_steer_deg": 3.0,  # per step
    "max_range": 30.0,  # m
    "half_fov_deg": 90.0,  # forward half-plane
    "sigma_range": 0.1,  # m
    "sigma_bearing_deg": 1.0,
    "sigma_heading_deg": 0.01,  # the optional known-heading sensor
    "gate_accept": 4.0,
    "gate_new": 25.0,
    "switch_distance": 1.0,  # m
    "loops": 1,
    "start_pose": [0.0, 0.0, 0.0],
}
_INT_KEYS = {"obs_every", "loops"}


class Scenario(eqx.Module):
    """A deterministic simulated course plus every parameter of the reference simulator.

    The true vehicle follows the waypoints with noise-free controls (Bailey & Nieto's EKF-SLAM and FastSLAM simulators), so its
    trajectory (the *course*) is the same for every Monte Carlo run and is computed once, at
    construction; runs differ only by control and observation noise (see `jaxslam.simulate`).
    All shapes are therefore static: ``num_epochs`` observation epochs of ``obs_every`` control
    steps, at most ``max_obs`` visible landmarks per epoch.

    Build one with `Scenario.create` (or `jaxslam.scenarios.loop`, `jaxslam.data.load_webmap`);
    change parameters with `Scenario.replace`.
    """

    landmarks: Float[Array, "n 2"]
    waypoints: Float[Array, "w 2"]
    course_poses: Float[Array, "t1 3"]  # true pose before each step, plus the final pose
    course_controls: Float[Array, "t 2"]  # noise-free (V, G) of each step
    params: dict = eqx.field(static=True)  # hashable view: see `config`
    num_epochs: int = eqx.field(static=True)
    max_obs: int = eqx.field(static=True)

    @classmethod
    def create(cls, landmarks, waypoints, **params) -> Scenario:
        """Build a scenario.

        **Arguments:**

        - `landmarks`: ``(n, 2)`` true landmark positions (m).
        - `waypoints`: ``(w, 2)`` waypoints of the closed course, driven ``loops`` times.
        - `**params`: any key of `jaxslam.sim.DEFAULTS` (angles in degrees).
        """
        unknown = sorted(set(params) - set(DEFAULTS))
        if unknown:
            raise ValueError(
                f"Scenario: unknown parameter(s) {unknown}; valid keys are {sorted(DEFAULTS)}"
            )
        p = dict(DEFAULTS)
        p.update(params)
        p = _validate_params(p)
        lm = _as_points(landmarks, "landmarks")
        wp = _as_points(waypoints, "waypoints")
        if wp.shape[0] == 0:
            raise ValueError("Scenario: at least one waypoint is required")
        poses, controls = _drive(p, wp)
        num_epochs = controls.shape[0] // p["obs_every"]
        if num_epochs == 0:
            raise ValueError("Scenario: the course is shorter than one observation epoch")
        t_used = num_epochs * p["obs_every"]
        poses, controls = poses[: t_used + 1], controls[:t_used]
        # The landmarks visible at each epoch depend only on the true pose: count the most.
        sensor = RangeBearing(p["max_range"], math.radians(p["half_fov_deg"]))
        epoch_poses = poses[p["obs_every"] :: p["obs_every"]]
        vis = np.asarray(
            jax.vmap(sensor.visible, (0, None))(jnp.asarray(epoch_poses), jnp.asarray(lm))
        )
        max_obs = max(int(vis.sum(axis=1).max(initial=0)), 1)
        return cls(
            landmarks=jnp.asarray(lm),
            waypoints=jnp.asarray(wp),
            course_poses=jnp.asarray(poses),
            course_controls=jnp.asarray(controls),
            params=_FrozenDict(p),
            num_epochs=int(num_epochs),
            max_obs=max_obs,
        )

    # -- views --------------------------------------------------------------------------------
    @property
    def config(self) -> dict[str, Any]:
        """All parameters plus landmarks and waypoints, JSON-serialisable."""
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.params.items()}
        d["landmarks"] = np.asarray(self.landmarks).tolist()
        d["waypoints"] = np.asarray(self.waypoints).tolist()
        return d

    def __getattr__(self, name):  # parameters read as attributes: scn.speed, scn.dt, ...
        params = object.__getattribute__(self, "params")
        if name in params:
            return params[name]
        raise AttributeError(name)

    @property
    def num_landmarks(self) -> int:
        return int(self.landmarks.shape[0])

    @property
    def steps_per_epoch(self) -> int:
        return int(self.params["obs_every"])

    @property
    def epoch_times(self) -> np.ndarray:
        """Time (s) of each observation epoch."""
        return (np.arange(1, self.num_epochs + 1) * self.steps_per_epoch) * self.params["dt"]

    def motion_model(self) -> Bicycle:
        return Bicycle(self.params["wheelbase"])

    def sensor(self) -> RangeBearing:
        return RangeBearing(self.params["max_range"], math.radians(self.params["half_fov_deg"]))

    def noise(self) -> NoiseParams:
        """The true simulation noise (per-step control sigmas, observation sigmas)."""
        p = self.params
        return NoiseParams.from_std(
            control=[p["sigma_v"], math.radians(p["sigma_steer_deg"])],
            obs=[p["sigma_range"], math.radians(p["sigma_bearing_deg"])],
        )

    def replace(self, **changes) -> Scenario:
        """A new scenario with some parameters (or ``landmarks``/``waypoints``) changed."""
        d = self.config
        d.update(changes)
        return Scenario.from_dict(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Scenario:
        d = dict(d)
        if "landmarks" not in d or "waypoints" not in d:
            raise ValueError("Scenario.from_dict: needs `landmarks` and `waypoints`")
        return cls.create(d.pop("landmarks"), d.pop("waypoints"), **d)

    def with_json(self, path: str | os.PathLike) -> Scenario:
        """Override parameters from a JSON file (an object of `DEFAULTS` keys, optionally with
        ``landmarks``/``waypoints`` lists)."""
        return self.replace(**read_json_object(path))


class _FrozenDict(dict):
    """A hashable dict (for static pytree metadata)."""

    def __hash__(self):
        return hash(tuple(sorted((k, _hashable(v)) for k, v in self.items())))

    def __setitem__(self, *a):  # pragma: no cover - immutability guard
        raise TypeError("Scenario parameters are immutable: use Scenario.replace")


def _hashable(v):
    return tuple(v) if isinstance(v, list | tuple) else v


def _as_points(a, name: str) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"Scenario: `{name}` must be numeric, got {e}") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"Scenario: `{name}` must have shape (n, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"Scenario: `{name}` contains NaN or inf")
    return arr


def _validate_params(p: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in p.items():
        if k == "start_pose":
            sp = np.asarray(v, dtype=float)
            if sp.shape != (3,) or not np.all(np.isfinite(sp)):
                raise ValueError(f"Scenario: start_pose must be 3 finite numbers, got {v!r}")
            out[k] = tuple(float(x) for x in sp)
            continue
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"Scenario: parameter `{k}` must be a number, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"Scenario: parameter `{k}` must be finite, got {v!r}")
        if k in _INT_KEYS:
            if int(v) != v or v < 1:
                raise ValueError(f"Scenario: `{k}` must be a positive integer, got {v!r}")
            v = int(v)
        else:
            v = float(v)
            nonneg = k in ("gate_accept", "gate_new")
            if (v < 0) if nonneg else (v <= 0):
                raise ValueError(f"Scenario: `{k}` must be {'>= 0' if nonneg else '> 0'}, got {v}")
        out[k] = v
    if out["gate_new"] < out["gate_accept"]:
        raise ValueError("Scenario: gate_new must be >= gate_accept")
    return out


def _drive(p: dict[str, Any], waypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run the reference waypoint controller with noise-free controls until the last loop ends.

    Returns the true poses before each step plus the final pose ``(T+1, 3)`` and the controls
    ``(T, 2)``. Implemented as one jitted scan with a done flag (the same `Bicycle` as the
    filter); the number of steps is read off eagerly, so downstream shapes are static.
    """
    model = Bicycle(p["wheelbase"])
    wp = jnp.asarray(waypoints)
    nw = wp.shape[0]
    dt, speed = p["dt"], p["speed"]
    max_g, max_dg = math.radians(p["max_steer_deg"]), math.radians(p["max_steer_rate_deg"]) * dt
    d_switch2 = p["switch_distance"] ** 2
    start = np.asarray(p["start_pose"], dtype=float)
    legs = np.concatenate([start[None, :2], np.asarray(waypoints)], axis=0)
    loop_len = np.sum(
        np.linalg.norm(np.diff(np.concatenate([legs[1:], legs[1:2]]), axis=0), axis=1)
    )
    first = np.linalg.norm(legs[1] - legs[0])
    max_steps = int(2.0 * (first + p["loops"] * loop_len) / (speed * dt)) + 4000

    def step(carry, _):
        pose, g, iwp, loop, done = carry
        cwp = wp[iwp]
        reached = jnp.sum((cwp - pose[:2]) ** 2) < d_switch2
        iwp_next = jnp.where(reached, iwp + 1, iwp)
        wrapped = iwp_next >= nw
        loop_next = jnp.where(wrapped, loop + 1, loop)
        finished = wrapped & (loop_next >= p["loops"])
        iwp_next = jnp.where(wrapped, 0, iwp_next)
        cwp = wp[iwp_next]
        dg = wrap_angle(jnp.arctan2(cwp[1] - pose[1], cwp[0] - pose[0]) - pose[2] - g)
        g_new = jnp.clip(g + jnp.clip(dg, -max_dg, max_dg), -max_g, max_g)
        now_done = done | finished
        control = jnp.stack([jnp.asarray(speed, pose.dtype), g_new])
        pose_new = jnp.where(now_done, pose, model(pose, control, dt))
        g_new = jnp.where(now_done, g, g_new)
        return (pose_new, g_new, iwp_next, loop_next, now_done), (pose, control, now_done)

    pose0 = jnp.asarray(start, dtype=float)
    init = (pose0, jnp.zeros_like(pose0[0]), jnp.int32(0), jnp.int32(0), jnp.bool_(False))
    run = jax.jit(lambda c: jax.lax.scan(step, c, None, length=max_steps))
    (_, _, _, _, done), (poses, controls, flags) = run(init)
    flags = np.asarray(flags)
    if not bool(done):
        raise ValueError(
            f"Scenario: the vehicle did not complete {p['loops']} loop(s) of the waypoints within "
            f"{max_steps} steps; check that the waypoints are reachable with the steering limits "
            "and that the switch distance is not too small."
        )
    n = int(np.argmax(flags))  # steps actually driven before the controller finished
    poses = np.asarray(poses)
    return np.asarray(poses[: n + 1]), np.asarray(controls)[:n]
