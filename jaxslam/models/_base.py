"""Abstract motion and observation models."""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractMotionModel(eqx.Module):
    """A vehicle motion model ``pose_k = f(pose_{k-1}, control_k, dt)``.

    Concrete models implement ``__call__``; they may override ``jacobians`` with a closed form
    (which the test suite checks against ``jax.jacfwd``).

    A model that moves the vehicle rigidly in its own frame (every planar vehicle model: see
    `transition_jacobian`) sets ``rigid = True``: its ``F_x`` is then
    ``rigid_jacobian(pose, next_pose)``, and `jaxslam.EKFSLAM` composes a whole epoch's steps in
    closed form instead of one 3x3 product at a time (the same numbers, far fewer kernels
    in reverse mode). The default, ``False``, is always correct.
    """

    control_dim: eqx.AbstractClassVar[int]
    rigid: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(
        self, pose: Float[Array, 3], control: Float[Array, " c"], dt: Float[Array, ""]
    ) -> Float[Array, 3]:
        """Propagate one step.

        **Arguments:**

        - `pose`: the pose ``(x, y, heading)`` before the step.
        - `control`: the control applied over the step.
        - `dt`: the step length in seconds.

        **Returns:** the pose after the step, heading wrapped to [-pi, pi).
        """

    def jacobians(
        self, pose: Float[Array, 3], control: Float[Array, " c"], dt: Float[Array, ""]
    ) -> tuple[Float[Array, "3 3"], Float[Array, "3 c"]]:
        """Jacobians ``(F_x, F_u)`` of the step w.r.t. pose and control (autodiff by default)."""
        return jax.jacfwd(self.__call__, argnums=(0, 1))(pose, control, dt)

    def transition_jacobian(
        self, pose: Float[Array, 3], next_pose: Float[Array, 3]
    ) -> Float[Array, "3 3"]:
        """``F_x`` written in terms of the two poses a step connects.

        A planar vehicle model moves the vehicle rigidly in its own frame (``f(T x) = T f(x)``
        for every rigid motion ``T`` of the plane), so ``F_x = [[I, J (p' - p)], [0, 1]]`` with
        ``J`` the 90-degree rotation: at ``next_pose = f(pose, u, dt)`` this *is*
        `jacobians` ``[0]`` (the test suite checks it for every shipped model). FEJ and ideal
        EKFs evaluate it at other pairs of poses (first estimates, the truth), which keeps the
        linearised system's unobservable heading direction (Huang, Mourikis & Roumeliotis 2008).
        A model that is not rigid-body equivariant must override this.
        """
        return rigid_jacobian(pose, next_pose)


def rigid_jacobian(pose: Float[Array, 3], point: Float[Array, " 2+"]) -> Float[Array, "3 3"]:
    """``[[1, 0, -(b_y - a_y)], [0, 1, b_x - a_x], [0, 0, 1]]`` for ``a = pose``, ``b = point``:
    the Jacobian w.r.t. ``pose`` of a point carried rigidly with the vehicle, expressed through
    where the point is (rows 0-1), plus the heading row."""
    d = point[:2] - pose[:2]
    zero, one = jnp.zeros_like(d[0]), jnp.ones_like(d[0])
    return jnp.stack(
        [
            jnp.stack([one, zero, -d[1]]),
            jnp.stack([zero, one, d[0]]),
            jnp.stack([zero, zero, one]),
        ]
    )


class AbstractObservationModel(eqx.Module):
    """A landmark observation model ``z = h(pose, landmark)`` with its inverse."""

    obs_dim: eqx.AbstractClassVar[int]

    @abc.abstractmethod
    def __call__(self, pose: Float[Array, 3], landmark: Float[Array, 2]) -> Float[Array, " o"]:
        """Predicted observation of ``landmark`` from ``pose``."""

    @abc.abstractmethod
    def residual(self, z: Float[Array, " o"], z_pred: Float[Array, " o"]) -> Float[Array, " o"]:
        """Innovation ``z - z_pred`` with angular components wrapped."""

    @abc.abstractmethod
    def inverse(self, pose: Float[Array, 3], z: Float[Array, " o"]) -> Float[Array, 2]:
        """Landmark position implied by observation ``z`` taken from ``pose``."""

    @abc.abstractmethod
    def visible(self, pose: Float[Array, 3], landmarks: Float[Array, "n 2"]) -> Array:
        """Boolean mask of the landmarks the sensor can see from ``pose``."""

    def is_valid(self, z: Float[Array, "*M o"]) -> Array:
        """Whether each observation is well formed (default: finite)."""
        return jnp.all(jnp.isfinite(z), axis=-1)

    def jacobians(
        self, pose: Float[Array, 3], landmark: Float[Array, 2]
    ) -> tuple[Float[Array, "o 3"], Float[Array, "o 2"]]:
        """Jacobians ``(H_v, H_f)`` w.r.t. the pose and the landmark (autodiff by default)."""
        return jax.jacfwd(self.__call__, argnums=(0, 1))(pose, landmark)

    def inverse_jacobians(
        self, pose: Float[Array, 3], z: Float[Array, " o"]
    ) -> tuple[Float[Array, "2 3"], Float[Array, "2 o"]]:
        """Jacobians ``(G_v, G_z)`` of the inverse observation."""
        return jax.jacfwd(self.inverse, argnums=(0, 1))(pose, z)
