"""Abstract motion and observation models."""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractMotionModel(eqx.Module):
    """A vehicle motion model ``pose_k = f(pose_{k-1}, control_k, dt)``.

    Concrete models implement ``__call__``; they may override ``jacobians`` with a closed form
    (which the test suite checks against ``jax.jacfwd``).
    """

    control_dim: eqx.AbstractClassVar[int]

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
