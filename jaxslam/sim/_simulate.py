"""Noisy controls and observations along a scenario's course (the reference simulator)."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, Int, PRNGKeyArray

from .._measurements import Measurements
from .._misc import wrap_angle
from .._xla import SIMULATOR_COMPILER_OPTIONS
from ..models import NoiseParams
from ._scenario import Scenario


class Truth(eqx.Module):
    """Ground truth at each epoch: `pose` ``(K, 3)`` and time `t` ``(K,)`` in seconds."""

    pose: Float[Array, "*K 3"]
    t: Float[Array, "*K"]


class SimData(eqx.Module):
    """One simulated run: `measurements` for the filter and `truth` for the metrics."""

    measurements: Measurements
    truth: Truth


_SENSOR_STREAM = 0x5E750  # the fold-in of an epoch's key that the sensor's imperfections use


def simulate_epoch(
    key: PRNGKeyArray, k: Int[Array, ""], scenario: Scenario, noise: NoiseParams
) -> SimData:
    """Measurements and truth of observation epoch ``k`` (0-based) of one run."""
    S = scenario.steps_per_epoch
    k_u, k_z, k_h = jr.split(key, 3)
    true_u = jax.lax.dynamic_slice_in_dim(scenario.course_controls, k * S, S)
    dtype = true_u.dtype
    controls = true_u + jr.normal(k_u, true_u.shape, dtype) * noise.control_std
    pose = scenario.course_poses[(k + 1) * S]
    sensor = scenario.sensor()
    p = scenario.params
    # The sensor's imperfections draw from keys of their own, and only where switched on, so
    # the reference's perfect sensor gives the same numbers as it always has.
    imperfect = p["detection_prob"] < 1 or p["outlier_prob"] > 0 or scenario.clutter_slots
    if imperfect:
        k_d, k_o, k_n, k_r, k_b = jr.split(jr.fold_in(key, _SENSOR_STREAM), 5)
    visible = sensor.visible(pose, scenario.landmarks)
    if p["detection_prob"] < 1:
        visible = visible & (jr.uniform(k_d, visible.shape, dtype) < p["detection_prob"])
    (ids,) = jnp.nonzero(visible, size=scenario.landmark_slots, fill_value=-1)
    valid = ids >= 0
    z_true = jax.vmap(sensor, (None, 0))(pose, scenario.landmarks[jnp.maximum(ids, 0)])
    eps = jr.normal(k_z, z_true.shape, dtype)
    if p["outlier_prob"] > 0:  # a gross error: the detection's noise scaled up
        outlier = jr.uniform(k_o, ids.shape, dtype) < p["outlier_prob"]
        eps = jnp.where(outlier[:, None], p["outlier_scale"] * eps, eps)
    z = z_true + eps * noise.obs_std
    z = z.at[:, 1].set(wrap_angle(z[:, 1]))
    z = jnp.where(valid[:, None], z, 0.0)
    C = scenario.clutter_slots
    if C:  # a Poisson number of false alarms (id -1), uniform in range and bearing
        n_fa = jnp.minimum(jr.poisson(k_n, p["clutter_rate"]), C)
        r = jr.uniform(k_r, (C,), dtype, sensor.min_range, sensor.max_range)
        b = jr.uniform(k_b, (C,), dtype, -sensor.half_fov, sensor.half_fov)
        fa = jnp.arange(C) < n_fa
        z = jnp.concatenate([z, jnp.where(fa[:, None], jnp.stack([r, b], -1), 0.0)])
        valid = jnp.concatenate([valid, fa])
        ids = jnp.concatenate([ids, jnp.full((C,), -1, ids.dtype)])
    sigma_h = jnp.deg2rad(scenario.params["sigma_heading_deg"])
    heading = wrap_angle(pose[2] + sigma_h * jr.normal(k_h, (), dtype))
    dt = jnp.full((S,), scenario.params["dt"], dtype)
    t = (k + 1) * S * scenario.params["dt"]
    meas = Measurements(controls, dt, z, valid, ids.astype(jnp.int32), heading)
    return SimData(meas, Truth(pose, jnp.asarray(t, dtype)))


def simulate(key: PRNGKeyArray, scenario: Scenario, noise: NoiseParams | None = None) -> SimData:
    """Simulate one run of a scenario.

    The true vehicle drives the scenario's (deterministic) course; the filter's controls are the
    true ``(V, G)`` plus white noise ``N(0, Q)`` at every step, and every ``obs_every`` steps the
    visible landmarks (sorted by id, padded to ``scenario.landmark_slots`` slots) are observed
    with noise ``N(0, R)``. A realistic sensor (the scenario's ``min_range``, ``detection_prob``,
    ``outlier_prob`` with ``outlier_scale``, ``clutter_rate``) misses each visible landmark with
    probability ``1 - detection_prob``, scales a detection's noise by ``outlier_scale`` with
    probability ``outlier_prob``, and adds a Poisson number of false alarms (id ``-1``, uniform
    in range and bearing over the field of view) in the last ``scenario.clutter_slots`` slots.
    Epoch ``k`` uses the key ``jax.random.fold_in(key, k)``, so the result is deterministic
    given ``key`` and independent of how epochs are batched. ``jax.vmap`` over keys
    gives a Monte Carlo batch.

    **Arguments:**

    - `key`: a PRNG key.
    - `scenario`: the `Scenario` (or a log's `Twin`, which simulates itself).
    - `noise`: the true noise (default: `scenario.noise()`).

    **Returns:** a `SimData` with leading axis ``K = scenario.num_epochs``.
    """
    if not isinstance(scenario, Scenario):  # another world, e.g. a log's `Twin`
        return scenario.simulate(key, noise)
    if noise is None:
        noise = scenario.noise()
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((key, scenario, noise)))
    # Called eagerly: one compiled program at the simulator's optimisation level
    # (`jaxslam._xla`). Traced (inside a jit, or an eager vmap): a nested jit, which a jit
    # inlines and an eager vmap compiles as one program, not one per operation (compile
    # options are for top-level programs only).
    return (_simulate_nested if traced else _simulate_compiled)(key, scenario, noise)


def _simulate(key, scenario, noise):
    ks = jnp.arange(scenario.num_epochs)
    keys = jax.vmap(jr.fold_in, (None, 0))(key, ks)
    return jax.vmap(simulate_epoch, (0, 0, None, None))(keys, ks, scenario, noise)


_simulate_compiled = functools.partial(eqx.filter_jit, compiler_options=SIMULATOR_COMPILER_OPTIONS)(
    _simulate
)
_simulate_nested = eqx.filter_jit(_simulate)
