"""Where FastSLAM draws each particle's pose from: one small final class per proposal.

- `MotionProposal`: FastSLAM 1.0 (Montemerlo et al. 2002): the motion model. Each particle
  samples its own control noise ``N(0, Q)`` at every control step in the prediction (times
  ``motion.noise_scale(dt)`` where the motion model has one); the update reweights only.
- `OptimalProposal`: FastSLAM 2.0 (Montemerlo et al. 2003): the locally optimal proposal. The
  prediction carries each particle's pose covariance through ``motion.jacobians``; the update
  samples the pose from the Gaussian that also conditions on the scan's re-observed landmarks,
  and reweights by the ratio of prior to proposal.

`FastSLAM(version=1|2)` picks one of these, `FastSLAM(proposal=...)` takes one; a new proposal
is one more subclass of `AbstractProposal` here.
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr

from .._misc import cholesky, symmetrize, wrap_angle
from ..models._base import step_trajectory

_LOG_2PI = math.log(2 * math.pi)


class AbstractProposal(eqx.Module):
    """A FastSLAM proposal: how the prediction moves the particles, what pose uncertainty an
    observation's innovation covariance carries, and how the update draws the pose."""

    version: ClassVar[int]

    @abc.abstractmethod
    def predict(self, motion, poses, pose_covs, Q, controls, dt, key, num_particles):
        """The particles' poses ``(P, 3)`` and pose covariances ``(P, 3, 3)`` after an epoch's
        control steps (`controls` ``(S, c)``, `dt` ``(S,)``); `key`: for a proposal that
        samples here (FastSLAM 1.0)."""

    def innovation_covariance(self, S, Hv, pose_cov):
        """A re-observed landmark's innovation covariance given its map part
        ``S = H_f P_f H_f^T + R`` (for association and NIS). Default: the map part alone."""
        return S

    @abc.abstractmethod
    def sample(self, sensor, eps, pose, pose_cov, means, covs, z, slots, upd, R):
        """One particle's pose for the update, drawn from the standard normal `eps` ``(3,)``,
        and the log of the weight's proposal correction (prior over proposal density at the
        sample; 0 for the motion model). `slots`, `upd`: each observation's landmark slot and
        whether it re-observes one."""


class MotionProposal(AbstractProposal):
    """FastSLAM 1.0: the motion model is the proposal."""

    version: ClassVar[int] = 1

    def predict(self, motion, poses, pose_covs, Q, controls, dt, key, num_particles):
        if key is None:
            raise ValueError("FastSLAM 1.0 samples control noise in `predict`: pass `key=`")
        dtype = poses.dtype
        LQ = _chol_jittered(Q, _jitter(Q))
        noise = jr.normal(key, (num_particles,) + controls.shape, dtype) @ LQ.T
        scale = getattr(motion, "noise_scale", None)  # e.g. `WhiteControlNoise`
        if scale is not None:
            noise = noise * jax.vmap(scale)(dt).astype(dtype)[None, :, None]

        # Both proposals go one step at a time (`step_trajectory`, not the closed form of
        # `AbstractMotionModel.trajectory` and EKFSLAM's pose covariance): batched over
        # particles the loop is cheap and the closed form's extra rotations are not (the
        # closed form ran both slower, docs/PERFORMANCE_HISTORY.md).
        def move(pose, eps):
            return step_trajectory(motion, pose, controls + eps, dt)[-1]

        return jax.vmap(move)(poses, noise), pose_covs

    def sample(self, sensor, eps, pose, pose_cov, means, covs, z, slots, upd, R):
        return pose, jnp.zeros((), pose.dtype)


class OptimalProposal(AbstractProposal):
    """FastSLAM 2.0: the locally optimal proposal."""

    version: ClassVar[int] = 2

    def predict(self, motion, poses, pose_covs, Q, controls, dt, key, num_particles):
        dtype = poses.dtype

        def move(pose, Pv):
            def step(carry, inp):
                x, Pv = carry
                u, h = inp
                Fx, Fu = motion.jacobians(x, u, h)
                Fx, Fu = Fx.astype(dtype), Fu.astype(dtype)
                Pv = Fx @ Pv @ Fx.T + Fu @ Q @ Fu.T
                return (motion(x, u, h).astype(dtype), Pv), None

            (x, Pv), _ = jax.lax.scan(step, (pose, Pv), (controls, dt))
            return x, symmetrize(Pv)

        return jax.vmap(move)(poses, pose_covs)

    def innovation_covariance(self, S, Hv, pose_cov):
        return S + Hv @ pose_cov @ Hv.T

    def sample(self, sensor, eps, pose, pose_cov, means, covs, z, slots, upd, R):
        """The locally optimal proposal of one particle, sampled as ``mean + chol(P_v) eps``.

        Sequentially over the re-observed landmarks (re-linearised at the refined mean),
        ``P_v <- (H_v^T S_j^-1 H_v + P_v^-1)^-1`` and ``mean += P_v H_v^T S_j^-1 nu_j`` with
        ``S_j = H_f P_f H_f^T + R``, written in the equivalent Kalman (Joseph) form so that a
        singular ``P_pred`` needs no inverse. Returns the sample ``x_s ~ N(mean, P_v)`` and
        ``log N(x_s; x_pred, P_pred) - log N(x_s; mean, P_v)``. The mean is carried as an offset
        from ``x_pred``, so that the densities are evaluated on small differences.
        """
        x_pred, P_pred = pose, pose_cov
        dtype = x_pred.dtype
        eye3 = jnp.eye(3, dtype=dtype)
        P_pred = symmetrize(P_pred)

        def step(carry, inp):
            delta, Pv = carry
            zm, j, u = inp
            x = _add_pose(x_pred, delta)
            m, C = means[j], covs[j]
            Hv, Hf = sensor.jacobians(x, m)
            nu = sensor.residual(zm, sensor(x, m))
            Sj = symmetrize(Hf @ C @ Hf.T + R)
            PHt = Pv @ Hv.T
            K = PHt @ _inv2(Hv @ PHt + Sj)[0]
            A = eye3 - K @ Hv
            Pv_new = symmetrize(A @ Pv @ A.T + K @ Sj @ K.T)
            delta_new = delta + K @ nu
            return (jnp.where(u, delta_new, delta), jnp.where(u, Pv_new, Pv)), None

        (delta, Pv), _ = jax.lax.scan(step, (jnp.zeros(3, dtype), P_pred), (z, slots, upd))
        jitter = _jitter(P_pred)
        L_prop = _chol_jittered(Pv, jitter)
        L_prior = _chol_jittered(P_pred, jitter)
        d_s = delta + L_prop @ eps
        x_s = _add_pose(x_pred, d_s)
        d_prior = d_s.at[2].set(_wrap_diff(d_s[2]))
        d_prop = d_s - delta
        d_prop = d_prop.at[2].set(_wrap_diff(d_prop[2]))
        log_ratio = _mvn_logpdf(d_prior, L_prior) - _mvn_logpdf(d_prop, L_prop)
        return x_s, log_ratio


PROPOSALS = {1: MotionProposal, 2: OptimalProposal}
"""The proposals by FastSLAM version."""


# -- small closed forms (shared with `jaxslam.filters._fastslam`) ---------------------------
def _wrap_diff(a):
    """Wrap an angle difference to [-pi, pi] without the rounding of `wrap_angle` near zero
    (``(a + pi) mod 2 pi - pi`` loses the low bits of a tiny ``a``; this returns it exactly)."""
    two_pi = 2 * math.pi
    return a - two_pi * jnp.round(a / two_pi)


def _add_pose(x, d):
    y = x + d
    return y.at[2].set(wrap_angle(y[2]))


def _inv2(S):
    """Inverse and log-determinant of a symmetric positive definite 2x2 matrix, in closed form
    (elementwise, so batches of them vectorise well on every backend)."""
    a, b, d = S[0, 0], 0.5 * (S[0, 1] + S[1, 0]), S[1, 1]
    det = a * d - b * b
    inv = jnp.stack([jnp.stack([d, -b]), jnp.stack([-b, a])]) / det
    return inv, jnp.log(det)


def _chol3(A, floor):
    """Lower Cholesky factor of a symmetric positive (semi-)definite 3x3 matrix, in closed form;
    the pivots are kept ``>= floor > 0``, so rounding cannot make a near-singular matrix NaN."""
    l00 = jnp.sqrt(jnp.maximum(A[0, 0], floor))
    l10 = A[1, 0] / l00
    l20 = A[2, 0] / l00
    l11 = jnp.sqrt(jnp.maximum(A[1, 1] - l10 * l10, floor))
    l21 = (A[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(jnp.maximum(A[2, 2] - l20 * l20 - l21 * l21, floor))
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, z, z]), jnp.stack([l10, l11, z]), jnp.stack([l20, l21, l22])])


def _mvn_logpdf(x, L):
    """``log N(x; 0, L L^T)`` for a lower-triangular 3x3 ``L`` (forward substitution)."""
    v0 = x[0] / L[0, 0]
    v1 = (x[1] - L[1, 0] * v0) / L[1, 1]
    v2 = (x[2] - L[2, 0] * v0 - L[2, 1] * v1) / L[2, 2]
    maha = v0 * v0 + v1 * v1 + v2 * v2
    return -0.5 * maha - jnp.sum(jnp.log(jnp.diagonal(L))) - 1.5 * _LOG_2PI


def _jitter(P):
    """A tiny diagonal loading relative to the dtype's resolution and ``P``'s scale, so that a
    (near-)singular covariance (e.g. zero control noise) can be Cholesky-factored."""
    eps = jnp.finfo(P.dtype).eps
    scale = jnp.abs(jnp.trace(P)) / P.shape[-1]
    return eps * scale + eps * eps


def _chol_jittered(P, jitter):
    """Cholesky factor of ``P + jitter I`` for a symmetric positive semi-definite ``P``."""
    n = P.shape[-1]
    A = symmetrize(P) + jitter * jnp.eye(n, dtype=P.dtype)
    return _chol3(A, jitter) if n == 3 else cholesky(A)
