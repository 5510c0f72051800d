from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import wrap_angle
from ._base import AbstractMotionModel, register_motion_model


@register_motion_model(
    "bicycle", controls=("v", "steer"), params={"wheelbase": None}, positive=("wheelbase",)
)
class Bicycle(AbstractMotionModel):
    """The reference vehicle: a front-wheel-referenced bicycle, control ``(V, G)``.

    ``x += V dt cos(phi + G)``, ``y += V dt sin(phi + G)``, ``phi += V dt sin(G) / wheelbase``.
    """

    wheelbase: Float[Array, ""]
    control_dim: ClassVar[int] = 2
    rigid: ClassVar[bool] = True

    def __init__(self, wheelbase: ArrayLike = 4.0):
        """**Arguments:** `wheelbase`: distance between the axles in metres (> 0)."""
        self.wheelbase = jnp.asarray(wheelbase, dtype=float)

    def __call__(self, pose, control, dt):
        v, g = control[0], control[1]
        a = pose[2] + g
        return jnp.stack(
            [
                pose[0] + v * dt * jnp.cos(a),
                pose[1] + v * dt * jnp.sin(a),
                wrap_angle(pose[2] + v * dt * jnp.sin(g) / self.wheelbase),
            ]
        )

    def jacobians(self, pose, control, dt):
        v, g = control[0], control[1]
        s, c = jnp.sin(pose[2] + g), jnp.cos(pose[2] + g)
        vdt = v * dt
        zero, one = jnp.zeros_like(s), jnp.ones_like(s)
        Fx = jnp.stack(
            [
                jnp.stack([one, zero, -vdt * s]),
                jnp.stack([zero, one, vdt * c]),
                jnp.stack([zero, zero, one]),
            ]
        )
        Fu = jnp.stack(
            [
                jnp.stack([dt * c, -vdt * s]),
                jnp.stack([dt * s, vdt * c]),
                jnp.stack([dt * jnp.sin(g) / self.wheelbase, vdt * jnp.cos(g) / self.wheelbase]),
            ]
        )
        return Fx, Fu
