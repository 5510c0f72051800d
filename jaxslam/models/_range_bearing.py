from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp

from .._misc import safe_atan2, safe_norm, wrap_angle
from ._base import AbstractObservationModel


class RangeBearing(AbstractObservationModel):
    """Range-bearing sensor: ``z = (|m - p|, atan2(dy, dx) - phi)``.

    A landmark is visible when it is closer than ``max_range`` (and not nearer than
    ``min_range``) and its bearing lies within ``+-half_fov`` (the reference sensor: 30 m,
    forward half-plane, ``half_fov = pi/2``, no minimum range).

    All functions are safe at the degenerate point ``m == p`` (value and gradient finite), so
    unused landmark slots can be evaluated and masked without NaN gradients.
    """

    max_range: float
    half_fov: float
    min_range: float
    obs_dim: ClassVar[int] = 2

    def __init__(
        self,
        max_range: float = 30.0,
        half_fov: float = float(jnp.pi / 2),
        min_range: float = 0.0,
    ):
        """**Arguments:**

        - `max_range`: sensor range in metres.
        - `half_fov`: half field of view in radians (``pi/2``: the forward half-plane).
        - `min_range`: the nearest range seen, in metres (default 0).
        """
        if not max_range > 0:
            raise ValueError(f"RangeBearing: max_range must be > 0, got {max_range}")
        if not 0 < half_fov <= float(jnp.pi):
            raise ValueError(f"RangeBearing: half_fov must be in (0, pi], got {half_fov}")
        if not 0 <= min_range < max_range:
            raise ValueError(f"RangeBearing: min_range must be in [0, max_range), got {min_range}")
        self.max_range = float(max_range)
        self.half_fov = float(half_fov)
        self.min_range = float(min_range)

    def __call__(self, pose, landmark):
        d = landmark - pose[:2]
        r, _ = safe_norm(d)
        return jnp.stack([r, wrap_angle(safe_atan2(d[1], d[0]) - pose[2])])

    def is_valid(self, z):
        return jnp.all(jnp.isfinite(z), axis=-1) & (z[..., 0] >= 0)

    def footprint(self):
        return (self.max_range - self.min_range) * 2.0 * self.half_fov

    def residual(self, z, z_pred):
        nu = z - z_pred
        return nu.at[..., 1].set(wrap_angle(nu[..., 1]))

    def jacobians(self, pose, landmark):
        d = landmark - pose[:2]
        dx, dy = d[0], d[1]
        r, degenerate = safe_norm(d)
        r = jnp.where(degenerate, 1.0, r)
        q = r * r
        zero, one = jnp.zeros_like(r), jnp.ones_like(r)
        Hf = jnp.stack([jnp.stack([dx / r, dy / r]), jnp.stack([-dy / q, dx / q])])
        Hv = jnp.concatenate([-Hf, jnp.stack([zero, -one])[:, None]], axis=1)
        return Hv, Hf

    def inverse(self, pose, z):
        a = pose[2] + z[1]
        return jnp.stack([pose[0] + z[0] * jnp.cos(a), pose[1] + z[0] * jnp.sin(a)])

    def inverse_jacobians(self, pose, z):
        r = z[0]
        a = pose[2] + z[1]
        s, c = jnp.sin(a), jnp.cos(a)
        zero, one = jnp.zeros_like(s), jnp.ones_like(s)
        Gv = jnp.stack([jnp.stack([one, zero, -r * s]), jnp.stack([zero, one, r * c])])
        Gz = jnp.stack([jnp.stack([c, -r * s]), jnp.stack([s, r * c])])
        return Gv, Gz

    def visible(self, pose, landmarks):
        d = landmarks - pose[:2]
        d2 = jnp.sum(d * d, axis=-1)
        bearing = wrap_angle(jnp.arctan2(d[..., 1], d[..., 0]) - pose[2])
        in_range = d2 < self.max_range**2
        if self.min_range > 0:
            in_range = in_range & (d2 >= self.min_range**2)
        if self.half_fov >= float(jnp.pi):
            return in_range
        return in_range & (jnp.abs(bearing) < self.half_fov)
