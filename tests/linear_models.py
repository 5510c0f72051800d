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

    def footprint(self):
        return 100.0 * 100.0  # a 100 m x 100 m field


def linear_problem(
    K: int,
    N: int,
    seed: int,
    *,
    steps: int,
    dt: float,
    q,
    r,
    half_width: float,
    stagger: int = 0,
):
    """A simulated run of the linear model: ``steps`` noisy velocity controls per epoch (true
    velocity noise std `q`), `N` landmarks uniform in ``[-half_width, half_width]^2``, landmark
    ``j`` observed (relative position, noise std `r`) from epoch ``stagger * j`` on. Returns
    ``(measurements, u, z, valid)``."""
    import numpy as np

    import jaxslam as js

    rng = np.random.default_rng(seed)
    q, r = np.asarray(q), np.asarray(r)
    u = rng.normal(size=(K, steps, 2)) + [1.0, 0.0]
    lm = rng.uniform(-half_width, half_width, size=(N, 2))
    p = np.zeros(2)
    z, valid = np.zeros((K, N, 2)), np.zeros((K, N), bool)
    for k in range(K):
        p = p + dt * (u[k] + rng.normal(size=(steps, 2)) * q).sum(0)  # truth with process noise
        for j in range(N):
            if k >= j * stagger:
                z[k, j] = lm[j] - p + rng.normal(size=2) * r
                valid[k, j] = True
    meas = js.Measurements(
        controls=jnp.asarray(u),
        dt=jnp.full((K, steps), dt),
        z=jnp.asarray(z),
        valid=jnp.asarray(valid),
        ids=jnp.asarray(np.where(valid, np.arange(N), -1), jnp.int32),
        heading=jnp.zeros(K),
    )
    return meas, u, z, valid
