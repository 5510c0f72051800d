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
from ..models import AbstractMotionModel, NoiseParams, RangeBearing, motion_model_registry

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
    # The filters' initial pose std (m, m, deg): each run's initial estimate is drawn from it.
    "start_std": [0.0, 0.0, 0.0],
    "motion": "bicycle",  # a registered motion model (`jaxslam.models.motion_model_registry`)
    "motion_params": {},  # its parameters, other than the bicycle's `wheelbase`
    "max_turn_rate_deg": 30.0,  # deg/s: the turn-rate waypoint controller's limit
    "turn_gain": 1.0,  # 1/s: its turn rate per radian of heading error
    # The sensor as users have it (the defaults: the reference's perfect sensor).
    "min_range": 0.0,  # m: nearer landmarks are not seen
    "detection_prob": 1.0,  # each visible landmark is detected with this probability
    "clutter_rate": 0.0,  # mean false alarms per scan (Poisson), uniform over the footprint
    "clutter_slots": 0,  # padded false-alarm slots per scan (0: enough, see `clutter_slots`)
    "outlier_prob": 0.0,  # a detection's noise is `outlier_scale` times larger
    "outlier_scale": 10.0,
}
_INT_KEYS = {"obs_every", "loops"}
# Keys that may be 0 (with their bounds checked in `_check_sensor`).
_NONNEG_KEYS = {"gate_accept", "gate_new", "min_range", "clutter_rate", "outlier_prob"}
# The clutter tail a scan's padded slots must hold: P(more false alarms than slots) below this.
CLUTTER_TAIL = 1e-6
_SPECIAL_KEYS = {"start_pose", "start_std", "motion", "motion_params"}


class Scenario(eqx.Module):
    """A deterministic simulated course plus every parameter of the reference simulator.

    A scenario is a motion model (``motion``, any registered model: the reference
    ``bicycle``, ``unicycle``, ``acfr_ute``, ...), a true course, a map, a sensor and noise.
    The course is either *waypoints* driven by a controller with noise-free controls (Bailey &
    Nieto's EKF-SLAM and FastSLAM simulators: the steering controller for models steered by an
    angle, a turn-rate controller for ``(v, omega)`` models), or a *control program*, a table
    of true controls against time. Either way the trajectory (the *course*) is the same for
    every Monte Carlo run and is computed once, at construction; runs differ only by control
    and observation noise (see `jaxslam.simulate`). All shapes are therefore static:
    ``num_epochs`` observation epochs of ``obs_every`` control steps, at most ``max_obs``
    visible landmarks per epoch.

    Build one with `Scenario.create` (or the built-ins of `jaxslam.scenarios`,
    `jaxslam.data.load_webmap`); change parameters with `Scenario.replace`.
    """

    landmarks: Float[Array, "n 2"]
    waypoints: Float[Array, "w 2"]
    program: Float[Array, "p c1"]  # (duration s, true controls...) rows; (0, 3) for waypoints
    course_poses: Float[Array, "t1 3"]  # true pose before each step, plus the final pose
    course_controls: Float[Array, "t 2"]  # noise-free (V, G) of each step
    params: dict = eqx.field(static=True)  # hashable view: see `config`
    num_epochs: int = eqx.field(static=True)
    max_obs: int = eqx.field(static=True)

    @classmethod
    def create(cls, landmarks, waypoints=None, *, program=None, **params) -> Scenario:
        """Build a scenario.

        **Arguments:**

        - `landmarks`: ``(n, 2)`` true landmark positions (m).
        - `waypoints`: ``(w, 2)`` waypoints of the closed course, driven ``loops`` times by the
          model's waypoint controller; or
        - `program`: a control program instead, ``(p, 1 + control_dim)`` rows ``(duration s,
          true control...)``, each control held for its duration (whole steps of ``dt``); the
          program runs ``loops`` times. E.g. ``[[62.8, 1.0, 0.1]]``: a unicycle's circle of
          10 m radius.
        - `**params`: any key of `jaxslam.sim.DEFAULTS` (angles in degrees; ``sigma_steer_deg``
          is the second control's sigma: degrees of steering, or deg/s of turn rate).
        """
        unknown = sorted(set(params) - set(DEFAULTS))
        if unknown:
            raise ValueError(
                f"Scenario: unknown parameter(s) {unknown}; valid keys are {sorted(DEFAULTS)}"
            )
        p = dict(DEFAULTS)
        p.update(params)
        p = _validate_params(p)
        model = _motion_model(p)  # checks the model and its parameters
        lm = _as_points(landmarks, "landmarks")
        wp = np.zeros((0, 2)) if waypoints is None else _as_points(waypoints, "waypoints")
        prog = _as_program(program, model.control_dim)
        if (wp.shape[0] > 0) == (prog.shape[0] > 0):
            raise ValueError(
                "Scenario: give either waypoints (at least one) or a control program, not "
                f"{'both' if wp.shape[0] else 'neither'}"
            )
        if wp.shape[0]:
            poses, controls = _drive(p, wp, model)
        else:
            poses, controls = _run_program(p, prog, model)
        num_epochs = controls.shape[0] // p["obs_every"]
        if num_epochs == 0:
            raise ValueError(
                f"Scenario: the course ({controls.shape[0]} steps of {p['dt']} s) is shorter "
                f"than one observation epoch ({p['obs_every']} steps)"
            )
        t_used = num_epochs * p["obs_every"]
        poses, controls = poses[: t_used + 1], controls[:t_used]
        # The landmarks visible at each epoch depend only on the true pose: count the most.
        sensor = _sensor(p)
        epoch_poses = poses[p["obs_every"] :: p["obs_every"]]
        vis = np.asarray(
            jax.vmap(sensor.visible, (0, None))(jnp.asarray(epoch_poses), jnp.asarray(lm))
        )
        if not vis.any():
            raise ValueError(
                "Scenario: no landmark is ever within the sensor's range and field of view "
                f"(max_range {p['max_range']} m, half_fov_deg {p['half_fov_deg']}) along the "
                "course: the course leaves no observation"
            )
        # Observation slots: the most landmarks visible at once, then the false-alarm slots.
        max_obs = max(int(vis.sum(axis=1).max(initial=0)), 1) + _clutter_slots(p)
        return cls(
            landmarks=jnp.asarray(lm),
            waypoints=jnp.asarray(wp),
            program=jnp.asarray(prog),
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
        d = {k: _plain(v) for k, v in self.params.items()}
        d["landmarks"] = np.asarray(self.landmarks).tolist()
        d["waypoints"] = np.asarray(self.waypoints).tolist()
        if self.program.shape[0]:
            d["program"] = np.asarray(self.program).tolist()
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

    def motion_model(self) -> AbstractMotionModel:
        """The true motion model (``motion``): the bicycle of ``wheelbase``, or the registered
        model of that name with ``motion_params``."""
        return _motion_model(self.params)

    @property
    def motion_spec(self) -> tuple[str, dict[str, float]]:
        """The motion model as a log names it: ``(motion.model, motion.*)`` parameters."""
        entry, values = _motion_spec(self.params)
        return entry.name, {k: float(v) for k, v in values.items()}

    def sensor(self) -> RangeBearing:
        return _sensor(self.params)

    # -- what a Monte Carlo study reads of a simulated world (`Twin` has the same) ---------------
    @property
    def start_pose(self) -> Float[Array, " 3"]:
        """The true (and the filters' initial) pose."""
        return jnp.asarray(self.params["start_pose"], dtype=self.course_poses.dtype)

    @property
    def start_cov(self) -> np.ndarray:
        """The filters' initial pose covariance ``diag(start_std)^2`` (heading in rad): a
        study draws each run's initial estimate from ``N(start_pose, start_cov)``."""
        sx, sy, sh = self.params["start_std"]
        return np.diag([sx * sx, sy * sy, math.radians(sh) ** 2])

    @property
    def epoch_poses(self) -> np.ndarray:
        """The true pose at each observation epoch, ``(K, 3)``."""
        S = self.steps_per_epoch
        return np.asarray(self.course_poses)[S::S][: self.num_epochs]

    def simulate(self, key, noise: NoiseParams | None = None):
        """One simulated run (`jaxslam.simulate`)."""
        from ._simulate import simulate

        return simulate(key, self, noise)

    @property
    def clutter_slots(self) -> int:
        """The padded false-alarm slots of each scan (the last ones): ``clutter_slots``, or
        where that is 0 the fewest that hold the Poisson number of false alarms but for a tail
        below `CLUTTER_TAIL` (a draw beyond them is cut to them)."""
        return _clutter_slots(self.params)

    @property
    def landmark_slots(self) -> int:
        """The observation slots of landmark detections (the first ones)."""
        return self.max_obs - self.clutter_slots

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
        """A scenario from its `config` form: ``landmarks``, ``waypoints`` or ``program``, and
        any parameters (the others at their defaults)."""
        d = dict(d)
        if "landmarks" not in d or ("waypoints" not in d and "program" not in d):
            raise ValueError(
                "Scenario.from_dict: needs `landmarks`, and `waypoints` or a control `program`"
            )
        waypoints, program = d.pop("waypoints", None), d.pop("program", None)
        if program is not None and waypoints is not None and len(waypoints) == 0:
            waypoints = None  # a program's config lists no waypoints
        return cls.create(d.pop("landmarks"), waypoints, program=program, **d)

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
    if isinstance(v, dict):
        return tuple(sorted((k, _hashable(x)) for k, x in v.items()))
    return tuple(v) if isinstance(v, list | tuple) else v


def _plain(v):
    """A parameter value in JSON's form."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return list(v) if isinstance(v, tuple) else v


def _sensor(p) -> RangeBearing:
    return RangeBearing(p["max_range"], math.radians(p["half_fov_deg"]), p["min_range"])


def _clutter_slots(p) -> int:
    return p["clutter_slots"] or clutter_slots_for(p["clutter_rate"])


def _motion_model(p) -> AbstractMotionModel:
    """The registered motion model ``p["motion"]`` with its parameters (the bicycle's
    ``wheelbase``; ``motion_params`` otherwise, checked against the registry's)."""
    entry, values = _motion_spec(p)
    return entry.from_params(values)


def _motion_spec(p):
    """The registry entry of ``p["motion"]`` and its checked parameters, defaults filled in."""
    models = motion_model_registry()
    name = p["motion"]
    if name not in models:
        raise ValueError(f"Scenario: unknown motion model {name!r}; known: {', '.join(models)}")
    entry = models[name]
    given = dict(p["motion_params"])
    if name == "bicycle":
        if given:
            raise ValueError(
                f"Scenario: the bicycle takes `wheelbase`, not motion_params {sorted(given)}"
            )
        given = {"wheelbase": p["wheelbase"]}
    unknown = sorted(set(given) - set(entry.params))
    if unknown:
        raise ValueError(
            f"Scenario: motion_params {unknown} unknown to {name!r}; it takes "
            f"{sorted(entry.params) or 'none'}"
        )
    values = {**{k: v for k, v in entry.params.items() if v is not None}, **given}
    missing = sorted(set(entry.params) - set(values))
    if missing:
        raise ValueError(f"Scenario: {name!r} needs motion_params {missing}")
    for k in entry.positive:
        if not values[k] > 0:
            raise ValueError(f"Scenario: motion_params.{k} of {name!r} must be > 0")
    return entry, values


def _as_program(program, control_dim: int) -> np.ndarray:
    width = 1 + control_dim
    if program is None:
        return np.zeros((0, width))
    try:
        arr = np.asarray(program, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"Scenario: the control `program` must be numeric, got {e}") from None
    if arr.ndim != 2 or arr.shape[1] != width or arr.shape[0] == 0:
        raise ValueError(
            f"Scenario: the control `program` must have shape (p >= 1, {width}): rows (duration "
            f"s, {control_dim} controls), got {arr.shape}"
        )
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        raise ValueError(
            f"Scenario: the control `program`'s row {int(np.argmax(bad))} has NaN or inf"
        )
    if np.any(arr[:, 0] <= 0):
        raise ValueError(
            f"Scenario: the control `program`'s row {int(np.argmax(arr[:, 0] <= 0))} has a "
            "duration <= 0"
        )
    return arr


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
        if k == "motion":
            if not isinstance(v, str):
                raise ValueError(f"Scenario: `motion` must be a model name, got {v!r}")
            out[k] = v
            continue
        if k == "motion_params":
            if not isinstance(v, dict) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in v.values()
            ):
                raise ValueError(
                    f"Scenario: `motion_params` must be an object of finite numbers, got {v!r}"
                )
            out[k] = _FrozenDict({str(a): float(x) for a, x in v.items()})
            continue
        if k == "start_pose":
            sp = np.asarray(v, dtype=float)
            if sp.shape != (3,) or not np.all(np.isfinite(sp)):
                raise ValueError(f"Scenario: start_pose must be 3 finite numbers, got {v!r}")
            out[k] = tuple(float(x) for x in sp)
            continue
        if k == "start_std":
            sd = np.asarray(v, dtype=float)
            if sd.shape != (3,) or not np.all(np.isfinite(sd)) or np.any(sd < 0):
                raise ValueError(
                    f"Scenario: start_std must be 3 finite numbers >= 0 (m, m, deg), got {v!r}"
                )
            out[k] = tuple(float(x) for x in sd)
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
            if k == "clutter_slots":
                if int(v) != v or v < 0:
                    raise ValueError(
                        f"Scenario: `clutter_slots` must be an integer >= 0, got {v!r}"
                    )
                out[k] = int(v)
                continue
            v = float(v)
            nonneg = k in _NONNEG_KEYS
            if (v < 0) if nonneg else (v <= 0):
                raise ValueError(f"Scenario: `{k}` must be {'>= 0' if nonneg else '> 0'}, got {v}")
        out[k] = v
    if out["gate_new"] < out["gate_accept"]:
        raise ValueError("Scenario: gate_new must be >= gate_accept")
    _check_sensor(out)
    return out


def _check_sensor(p: dict[str, Any]) -> None:
    """The realistic-sensor parameters: bounds, and enough false-alarm slots."""
    if not p["min_range"] < p["max_range"]:
        raise ValueError(
            f"Scenario: min_range ({p['min_range']} m) must be below max_range ({p['max_range']} m)"
        )
    if not p["detection_prob"] <= 1:
        raise ValueError(f"Scenario: detection_prob must be in (0, 1], got {p['detection_prob']}")
    if not p["outlier_prob"] < 1:
        raise ValueError(f"Scenario: outlier_prob must be in [0, 1), got {p['outlier_prob']}")
    if not p["outlier_scale"] >= 1:
        raise ValueError(f"Scenario: outlier_scale must be >= 1, got {p['outlier_scale']}")
    rate, slots = p["clutter_rate"], p["clutter_slots"]
    if slots and rate > 0:
        tail = poisson_tail(rate, slots)
        if tail >= CLUTTER_TAIL:
            raise ValueError(
                f"Scenario: more false alarms than slots: with clutter_rate {rate} per scan, "
                f"P(more than clutter_slots={slots}) = {tail:.3g} per scan (must be below "
                f"{CLUTTER_TAIL:g}); use clutter_slots >= {clutter_slots_for(rate)} (or 0: "
                "chosen so)"
            )
    if slots and rate == 0:
        raise ValueError(f"Scenario: clutter_slots {slots} given but clutter_rate is 0")


def poisson_tail(rate: float, n: int) -> float:
    """``P(N > n)`` for ``N ~ Poisson(rate)``."""
    term = cdf = math.exp(-rate)
    for k in range(1, n + 1):
        term *= rate / k
        cdf += term
    return max(1.0 - cdf, 0.0)


def clutter_slots_for(rate: float) -> int:
    """The fewest padded slots that hold a scan's false alarms but for a tail below
    `CLUTTER_TAIL` (0 without clutter)."""
    if rate <= 0:
        return 0
    n = 0
    while poisson_tail(rate, n) >= CLUTTER_TAIL:
        n += 1
    return n


def _drive(
    p: dict[str, Any], waypoints: np.ndarray, model: AbstractMotionModel
) -> tuple[np.ndarray, np.ndarray]:
    """Run the waypoint controller with noise-free controls until the last loop ends.

    The controller: for a model steered by an angle (second control ``steer``), the reference
    simulator's (the steering angle turns towards the waypoint at ``max_steer_rate_deg``, within
    ``max_steer_deg``); for a ``(v, omega)`` model, a turn rate ``turn_gain`` times the heading
    error, within ``max_turn_rate_deg``. Speed ``speed``; the next waypoint once within
    ``switch_distance``.

    Returns the true poses before each step plus the final pose ``(T+1, 3)`` and the controls
    ``(T, 2)``. Implemented as one jitted scan with a done flag (the same model as the
    filter's); the number of steps is read off eagerly, so downstream shapes are static.
    """
    controls = motion_model_registry()[p["motion"]].controls
    if tuple(controls) not in (("v", "steer"), ("v", "omega")):
        raise ValueError(
            f"Scenario: no waypoint controller for {p['motion']!r} (controls {controls}): "
            "give a control program instead"
        )
    steered = controls[1] == "steer"
    wp = jnp.asarray(waypoints)
    nw = wp.shape[0]
    dt, speed = p["dt"], p["speed"]
    max_g, max_dg = math.radians(p["max_steer_deg"]), math.radians(p["max_steer_rate_deg"]) * dt
    max_w, gain = math.radians(p["max_turn_rate_deg"]), p["turn_gain"]
    d_switch2 = p["switch_distance"] ** 2
    start = np.asarray(p["start_pose"], dtype=float)
    legs = np.concatenate([start[None, :2], np.asarray(waypoints)], axis=0)
    loop_len = np.sum(
        np.linalg.norm(np.diff(np.concatenate([legs[1:], legs[1:2]]), axis=0), axis=1)
    )
    first = np.linalg.norm(legs[1] - legs[0])
    max_steps = int(2.0 * (first + p["loops"] * loop_len) / (speed * dt)) + 4000

    def turn(g, pose, cwp):
        bearing = jnp.arctan2(cwp[1] - pose[1], cwp[0] - pose[0]) - pose[2]
        if steered:  # the reference: steer towards the waypoint at a limited rate
            dg = wrap_angle(bearing - g)  # the reference's arithmetic order, bit for bit
            return jnp.clip(g + jnp.clip(dg, -max_dg, max_dg), -max_g, max_g)
        return jnp.clip(gain * wrap_angle(bearing), -max_w, max_w)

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
        g_new = turn(g, pose, cwp)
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


def _run_program(
    p: dict[str, Any], program: np.ndarray, model: AbstractMotionModel
) -> tuple[np.ndarray, np.ndarray]:
    """The course of a control program: each row's controls held for its duration (rounded to
    whole steps of ``dt``), the program repeated ``loops`` times; poses ``(T+1, 3)`` from the
    start pose by the model, controls ``(T, c)``."""
    dt = p["dt"]
    steps = np.rint(program[:, 0] / dt).astype(np.int64)
    if np.any(steps < 1):
        i = int(np.argmax(steps < 1))
        raise ValueError(
            f"Scenario: the control `program`'s row {i} lasts {program[i, 0]} s, less than one "
            f"step (dt {dt} s)"
        )
    controls = np.tile(np.repeat(program[:, 1:], steps, axis=0), (p["loops"], 1))

    def step(pose, u):
        return model(pose, u, dt), pose

    pose0 = jnp.asarray(p["start_pose"], dtype=float)
    last, poses = jax.jit(lambda u: jax.lax.scan(step, pose0, u))(jnp.asarray(controls))
    return np.concatenate([np.asarray(poses), np.asarray(last)[None]]), controls
