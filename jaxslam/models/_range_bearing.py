from __future__ import annotations

from typing import ClassVar

import jax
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

    def could_match(self, pose, pose_cov, landmarks, landmark_covs, z, R, gate):
        """The chord bound: an observation at ``(r, b)`` and a landmark at ``(r_n, b_n)``
        (polar about the sensor) lie at most ``|r - r_n| + r |b - b_n|`` apart, and an NIS
        below `gate` needs ``(r - r_n)^2 < gate S_rr`` and ``(b - b_n)^2 < gate S_bb`` (a
        quadratic form is at least each coordinate's square over its marginal variance). With
        ``S_rr <= tr C_n + R_rr + tr P_xy`` and ``S_bb <= tr C_n / r_n^2 + R_bb +
        tr P (1 + 1 / r_n^2)`` (the Jacobian rows' norms), a pair further apart than
        ``sqrt(gate S_rr) + r sqrt(gate S_bb)`` cannot pass the gate. The bound is widened by
        a relative 1e-4 against rounding; a landmark at the sensor always passes. The
        ``(M, N)`` test runs on separate x and y arrays, so that it vectorises over the slots."""
        lx, ly = landmarks[:, 0] - pose[0], landmarks[:, 1] - pose[1]  # (N,), about the pose
        r2 = lx * lx + ly * ly
        tr_c = landmark_covs[:, 0, 0] + landmark_covs[:, 1, 1]
        tr_pxy = pose_cov[0, 0] + pose_cov[1, 1]
        tr_p = tr_pxy + pose_cov[2, 2]
        at_sensor = r2 <= jnp.finfo(r2.dtype).tiny
        inv_r2 = 1.0 / jnp.where(at_sensor, 1.0, r2)
        widen = (1.0 + 1e-4) ** 2 * gate
        a = jnp.sqrt(widen * (tr_c + R[0, 0] + tr_pxy))
        c = jnp.sqrt(widen * (tr_c * inv_r2 + R[1, 1] + tr_p * (1.0 + inv_r2)))
        p = jax.vmap(self.inverse, in_axes=(None, 0))(pose, z)  # (M, 2): the observed points
        px, py = p[:, 0:1] - pose[0], p[:, 1:2] - pose[1]  # (M, 1)
        dx, dy = px - lx[None, :], py - ly[None, :]  # (M, N)
        reach = a[None, :] + jnp.abs(z[:, 0:1]) * c[None, :]
        return (dx * dx + dy * dy <= reach * reach) | at_sensor[None, :]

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
