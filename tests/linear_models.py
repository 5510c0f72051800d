"""Linear-Gaussian SLAM models for closed-form checks: with them the EKF is the exact Kalman
filter (used by the EKF's batch-posterior test and FastSLAM's likelihood and score checks)."""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp

from jaxslam.models import AbstractMotionModel, AbstractObservationModel


class Translate(AbstractMotionModel):
    """Linear motion: the position integrates a velocity control; the heading is fixed."""

    control_dim: ClassVar[int] = 2

    def __call__(self, pose, control, dt):
        return pose + dt * jnp.stack([control[0], control[1], jnp.zeros_like(dt)])


class Relative(AbstractObservationModel):
    """Linear observation: the landmark's position relative to the vehicle, world-aligned
    (identity in the landmark, minus identity in the position)."""

    obs_dim: ClassVar[int] = 2

    def __call__(self, pose, landmark):
        return landmark - pose[:2]

    def residual(self, z, z_pred):
        return z - z_pred

    def inverse(self, pose, z):
        return pose[:2] + z

    def visible(self, pose, landmarks):
        return jnp.ones(landmarks.shape[0], bool)
