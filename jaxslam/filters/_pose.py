"""The pose estimate between measurement updates: the time update of the pose marginal.

A filter is run epoch by epoch (`run_filter`): the ``S`` control steps of an epoch, then one
update. Its estimate at the end of each step in between is the time update of the pose
marginal alone, ``x <- f(x, u, dt)``, ``P_vv <- F_x P_vv F_x^T + F_u Q F_u^T`` (the landmarks
do not move, so the map does not enter): for `EKFSLAM` exactly the ``P_vv`` its prediction
carries, for `FastSLAM` the same Gaussian time update of its weighted particle mean and
covariance. Computed after the run from the saved epoch estimates, for every epoch at once,
so the filter's own scan is unchanged.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._measurements import Measurements
from .._misc import symmetrize
from .._xla import METRICS_COMPILER_OPTIONS
from ..models import AbstractMotionModel, NoiseParams


def propagate_pose(
    motion: AbstractMotionModel,
    params: NoiseParams,
    pose: Float[Array, 3],
    cov: Float[Array, "3 3"],
    controls: Float[Array, "S c"],
    dt: Float[Array, " S"],
) -> tuple[Float[Array, "S 3"], Float[Array, "S 3 3"]]:
    """The pose mean and covariance after each of ``S`` control steps from ``(pose, cov)``:
    the EKF time update of the pose marginal with the control noise ``params.Q`` (through the
    motion model's `jacobians`, so `WhiteControlNoise` scales it with each step's ``dt``). A
    ``dt = 0`` step leaves both unchanged."""
    dtype = jnp.result_type(pose, cov)
    Q = params.Q.astype(dtype)

    def step(carry, inp):
        x, P = carry
        u, h = inp
        Fx, Fu = motion.jacobians(x, u, h)
        x = motion(x, u, h).astype(dtype)
        P = symmetrize(Fx @ P @ Fx.T + Fu @ Q @ Fu.T)
        return (x, P), (x, P)

    init = (jnp.asarray(pose, dtype), jnp.asarray(cov, dtype))
    return jax.lax.scan(step, init, (jnp.asarray(controls, dtype), jnp.asarray(dt, dtype)))[1]


# A few small kernels per step: compiled at XLA's optimisation level 0, half the compile time
# of the default for a few milliseconds more of run time over a whole log.
@eqx.filter_jit(compiler_options=METRICS_COMPILER_OPTIONS)
def step_estimates(
    motion: AbstractMotionModel,
    params: NoiseParams,
    pose: Float[Array, "K 3"],
    pose_cov: Float[Array, "K 3 3"],
    data: Measurements,
    init_pose: Float[Array, 3] | None = None,
    init_cov: Float[Array, "3 3"] | None = None,
) -> tuple[Float[Array, "K S 3"], Float[Array, "K S 3 3"]]:
    """The filter's pose estimate after every control step of a run.

    **Arguments:**

    - `motion`, `params`: the filter's motion model and noise.
    - `pose`, `pose_cov`: the estimate after each epoch's update (`Trace.pose`,
      `Trace.pose_cov`).
    - `data`: the run's `Measurements` (``K`` epochs of ``S`` steps).
    - `init_pose`, `init_cov`: the estimate before the first epoch, as given to `run_filter`
      (default zeros).

    **Returns:** ``(poses, covs)`` of shapes ``(K, S, 3)`` and ``(K, S, 3, 3)``: epoch ``k``'s
    steps propagated from the estimate after epoch ``k - 1`` (`propagate_pose`). The last
    real step of an epoch is its prediction before the update.
    """
    dtype = pose.dtype
    p0 = jnp.zeros(3, dtype) if init_pose is None else jnp.asarray(init_pose, dtype)
    c0 = jnp.zeros((3, 3), dtype) if init_cov is None else jnp.asarray(init_cov, dtype)
    before = jnp.concatenate([p0[None], pose[:-1]])
    before_cov = jnp.concatenate([c0[None], pose_cov[:-1]])
    one = lambda x, P, u, h: propagate_pose(motion, params, x, P, u, h)  # noqa: E731
    return jax.vmap(one)(before, before_cov, data.controls, data.dt)


@eqx.filter_jit(compiler_options=METRICS_COMPILER_OPTIONS)
def propagate_poses(
    motion: AbstractMotionModel,
    params: NoiseParams,
    pose: Float[Array, "G 3"],
    cov: Float[Array, "G 3 3"],
    control: Float[Array, "G c"],
    dt: Float[Array, " G"],
) -> tuple[Float[Array, "G 3"], Float[Array, "G 3 3"]]:
    """`propagate_pose` of one step for each of ``G`` poses (vmapped): each pose and
    covariance after its control held for its ``dt``."""
    one = lambda x, P, u, h: propagate_pose(motion, params, x, P, u[None], h[None])  # noqa: E731
    poses, covs = jax.vmap(one)(pose, cov, control, dt)
    return poses[:, 0], covs[:, 0]
