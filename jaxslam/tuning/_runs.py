"""Simulated runs with biases, and the consistency of a filter over a batch of runs."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import PRNGKeyArray

from .. import metrics
from .._xla import SIMULATOR_COMPILER_OPTIONS, filter_jit
from ..filters import EKFSLAM
from ..models import NoiseParams
from ..sim import Scenario, SimData, simulate
from ._losses import batch_traces
from ._params import ModelParams


@functools.partial(eqx.filter_jit, compiler_options=SIMULATOR_COMPILER_OPTIONS)
def _simulate_runs(keys, scenario, noise, steering_bias, range_bias):
    data = jax.vmap(simulate, (0, None, None))(keys, scenario, noise)
    m = data.measurements
    controls = m.controls.at[..., 1].add(steering_bias)
    z = jnp.where(m.valid[..., None], m.z.at[..., 0].add(range_bias), m.z)
    m = eqx.tree_at(lambda a: (a.controls, a.z), m, (controls, z))
    return SimData(m, data.truth)


def simulate_runs(
    key: PRNGKeyArray,
    scenario: Scenario,
    runs: int,
    *,
    noise: NoiseParams | None = None,
    steering_bias: float = 0.0,
    range_bias: float = 0.0,
) -> SimData:
    """`runs` simulated runs of `scenario` (``jax.random.split(key, runs)``), optionally with a
    constant steering offset added to the filter's controls and a range offset added to the
    observations (the conventions of `SteeringBias` and `RangeBias`; truth is unchanged)."""
    if int(runs) != runs or runs < 1:
        raise ValueError(f"simulate_runs: runs must be a positive integer, got {runs!r}")
    noise = scenario.noise() if noise is None else noise
    dtype = scenario.course_poses.dtype
    return _simulate_runs(
        jr.split(key, int(runs)),
        scenario,
        noise,
        jnp.asarray(steering_bias, dtype),
        jnp.asarray(range_bias, dtype),
    )


@filter_jit
def _consistency(filt, params, data, init_pose):
    tr, truth = batch_traces(
        filt, params, data, pose=True, init_pose=init_pose, init_cov=None, checkpoint_every=None
    )
    e = metrics.pose_error(truth.pose, tr.pose)
    nees = metrics.nees(e, tr.pose_cov)
    return jnp.mean(nees, axis=0), jnp.sqrt(jnp.mean(jnp.sum(e[..., :2] ** 2, -1), axis=0))


def consistency(
    filt: EKFSLAM, params: ModelParams | NoiseParams, data: SimData, *, init_pose=None
) -> dict[str, np.ndarray]:
    """Average pose NEES ``anees (K,)`` over the runs and position RMSE ``rmse (K,)`` of the
    filter with `params` on the runs of `data` (forward only)."""
    anees, rmse = _consistency(filt, params, data, None if init_pose is None else init_pose)
    return {"anees": np.asarray(anees), "rmse": np.asarray(rmse)}
