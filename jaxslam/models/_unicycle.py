from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp

from .._misc import wrap_angle
from ._base import AbstractMotionModel, register_motion_model


@register_motion_model("unicycle", controls=("v", "omega"))
class Unicycle(AbstractMotionModel):
    """A unicycle, control ``(v, omega)``: ``x += v dt cos(phi)``, ``y += v dt sin(phi)``,
    ``phi += omega dt``."""

    control_dim: ClassVar[int] = 2
    rigid: ClassVar[bool] = True

    def __call__(self, pose, control, dt):
        v, w = control[0], control[1]
        return jnp.stack(
            [
                pose[0] + v * dt * jnp.cos(pose[2]),
                pose[1] + v * dt * jnp.sin(pose[2]),
                wrap_angle(pose[2] + w * dt),
            ]
        )

    def jacobians(self, pose, control, dt):
        v = control[0]
        s, c = jnp.sin(pose[2]), jnp.cos(pose[2])
        zero, one = jnp.zeros_like(s), jnp.ones_like(s)
        dt = dt * one
        Fx = jnp.stack(
            [
                jnp.stack([one, zero, -v * dt * s]),
                jnp.stack([zero, one, v * dt * c]),
                jnp.stack([zero, zero, one]),
            ]
        )
        Fu = jnp.stack(
            [
                jnp.stack([dt * c, zero]),
                jnp.stack([dt * s, zero]),
                jnp.stack([zero, dt]),
            ]
        )
        return Fx, Fu
