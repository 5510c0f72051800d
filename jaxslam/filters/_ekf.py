"""EKF-SLAM (SLAM_REFERENCE §2) with a fixed landmark capacity and static shapes."""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Bool, Float, Int

from .._misc import symmetrize, wrap_angle
from .._solution import RESULTS
from ..models import AbstractMotionModel, RangeBearing
from ..sim import Scenario
from ._association import (
    DROPPED,
    INVALID,
    NEW,
    expected_association,
    individual_compatibility,
    nearest_neighbour,
)
from ._base import AbstractFilter
from ._jcbb import jcbb

_LOG_2PI = math.log(2 * math.pi)


class EKFState(eqx.Module):
    """EKF-SLAM state: ``mean = (x, y, phi, m_0x, m_0y, ...)`` of size ``3 + 2N`` and its
    covariance; slot ``j`` holds a landmark where ``active[j]``.

    ``slot_id[j]`` is the true id of the observation that created slot ``j`` (``-1`` when not
    known), used to score the map against the truth. ``dropped`` counts new landmarks refused for
    lack of capacity, ``bad_data`` records non-finite or invalid measurements.
    """

    mean: Float[Array, " n"]
    cov: Float[Array, "n n"]
    active: Bool[Array, " N"]
    slot_id: Int[Array, " N"]
    dropped: Int[Array, ""]
    bad_data: Bool[Array, ""]


class EKFInfo(eqx.Module):
    """Per-epoch output of `EKFSLAM.update`.

    - `nis` ``(M,)``: ``nu^T S^-1 nu`` of each updated observation (individual ``S`` at the
      predicted state), 0 elsewhere;
    - `assoc` ``(M,)``: the landmark slot updated by each observation, or `NEW` (-1, augmented),
      `DISCARDED` (-2, ambiguous), `INVALID` (-3, empty slot), `DROPPED` (-4, no capacity);
    - `expected` ``(M,)``: the decision the true ids imply (the slot holding the observation's
      landmark, or `NEW`), for scoring data association;
    - `loglik`: ``log N(nu; 0, S)`` of the epoch's joint update (the innovation likelihood);
    - `whitened` ``(M, 2)``: the whitened innovations ``L^-1 nu`` (``S = L L^T``, rows in
      observation-slot order), 0 where not updated: ``sum(whitened**2)`` is the epoch's joint
      NIS and ``loglik = -sum(whitened**2)/2 - sum(log diag L) - n_updated log(2 pi)``. In batch
      mode ``L`` is the joint factor, in sequential mode each observation's own (residuals for
      least-squares tuning, see `jaxslam.tuning`).
    """

    nis: Float[Array, " M"]
    assoc: Int[Array, " M"]
    expected: Int[Array, " M"]
    loglik: Float[Array, ""]
    whitened: Float[Array, "M 2"]


class EKFSLAM(AbstractFilter):
    """EKF-SLAM with a fixed landmark capacity (static shapes for ``jit``/``vmap``).

    Prediction is O(n): only ``P_vv`` and ``P_vm`` change, and the steps of one epoch are folded
    into a single update of the cross-covariance. The measurement update associates (known ids or
    nearest neighbour with the reference gates), updates with all associated observations in one
    batch (default) or one at a time, then augments new landmarks with full correlations. The
    update is in Cholesky form (default) or Joseph form and keeps ``P`` symmetric.

    Everything is differentiable (reverse and forward mode) w.r.t. the noise parameters, the
    models' array fields and the data; degenerate branches (an unused landmark slot at the
    vehicle's position, masked observation slots) are guarded so gradients stay finite. Data
    association is discrete: nearest neighbour is decided on the forward pass (on
    stop-gradient NIS values) and held fixed for the gradient, i.e. the gradient is that of the
    filter with the association it actually chose.
    """

    motion: AbstractMotionModel
    sensor: RangeBearing
    capacity: int = eqx.field(static=True)
    association: Literal["nn", "known", "jcbb"] = eqx.field(static=True)
    update_mode: Literal["batch", "sequential"] = eqx.field(static=True)
    form: Literal["cholesky", "joseph"] = eqx.field(static=True)
    gate_accept: float = eqx.field(static=True)
    gate_new: float = eqx.field(static=True)
    heading_sensor: bool = eqx.field(static=True)
    heading_std: float = eqx.field(static=True)

    def __init__(
        self,
        motion: AbstractMotionModel,
        sensor: RangeBearing,
        capacity: int,
        *,
        association: Literal["nn", "known", "jcbb"] = "nn",
        update_mode: Literal["batch", "sequential"] = "batch",
        form: Literal["cholesky", "joseph"] = "cholesky",
        gate_accept: float = 4.0,
        gate_new: float = 25.0,
        heading_sensor: bool = False,
        heading_std: float = math.radians(0.01),
    ):
        """**Arguments:**

        - `motion`: the vehicle model (e.g. `jaxslam.Bicycle`).
        - `sensor`: the observation model (`jaxslam.RangeBearing`).
        - `capacity`: the number of landmark slots ``N`` (static; changing it recompiles).
        - `association`: ``"known"`` (the measurements' true ids; slot = id, so ids must be
          ``< capacity``), ``"nn"`` (nearest neighbour, individual compatibility) or ``"jcbb"``
          (joint compatibility branch and bound, Neira & Tardos 2001; bounded search). The
          association is discrete: it is chosen on the forward pass and held fixed for gradients.
        - `update_mode`: ``"batch"`` (one joint update per scan, linearised at the predicted
          state) or ``"sequential"`` (one observation at a time, re-linearised each time).
        - `form`: ``"cholesky"`` or ``"joseph"`` covariance update.
        - `gate_accept`, `gate_new`: NIS gates: associate if NIS < `gate_accept`; a new landmark
          only if the smallest NIS exceeds `gate_new`; discard in between.
        - `heading_sensor`: also fuse the measurements' `heading` each epoch (std `heading_std`).
        """
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"EKFSLAM: capacity must be a positive integer, got {capacity!r}")
        _check_choice("association", association, ("nn", "known", "jcbb"))
        _check_choice("update_mode", update_mode, ("batch", "sequential"))
        _check_choice("form", form, ("cholesky", "joseph"))
        if not 0 <= gate_accept <= gate_new:
            raise ValueError(
                f"EKFSLAM: need 0 <= gate_accept <= gate_new, got {gate_accept}, {gate_new}"
            )
        if not heading_std > 0:
            raise ValueError(f"EKFSLAM: heading_std must be > 0, got {heading_std}")
        self.motion = motion
        self.sensor = sensor
        self.capacity = int(capacity)
        self.association = association
        self.update_mode = update_mode
        self.form = form
        self.gate_accept = float(gate_accept)
        self.gate_new = float(gate_new)
        self.heading_sensor = bool(heading_sensor)
        self.heading_std = float(heading_std)

    @classmethod
    def from_scenario(cls, scenario: Scenario, capacity: int | None = None, **kwargs) -> EKFSLAM:
        """The filter the reference simulator runs on `scenario` (its vehicle, sensor and gates);
        capacity defaults to the number of landmarks (known association) or twice that (nearest
        neighbour, which may map spurious landmarks)."""
        p = scenario.params
        kwargs.setdefault("gate_accept", p["gate_accept"])
        kwargs.setdefault("gate_new", p["gate_new"])
        kwargs.setdefault("heading_std", math.radians(p["sigma_heading_deg"]))
        if capacity is None:  # nearest neighbour may map spurious landmarks: leave headroom
            n = scenario.num_landmarks
            capacity = n if kwargs.get("association", "nn") == "known" else 2 * n
        cap = capacity
        return cls(scenario.motion_model(), scenario.sensor(), cap, **kwargs)

    # -- the triple ---------------------------------------------------------------------------
    def init(self, params, pose, pose_cov, *, key=None):
        n = 3 + 2 * self.capacity
        pose = jnp.asarray(pose, dtype=float)
        mean = jnp.zeros(n, pose.dtype).at[:3].set(pose)
        cov = jnp.zeros((n, n), pose.dtype).at[:3, :3].set(jnp.asarray(pose_cov, pose.dtype))
        return EKFState(
            mean=mean,
            cov=cov,
            active=jnp.zeros(self.capacity, bool),
            slot_id=jnp.full(self.capacity, -1, jnp.int32),
            dropped=jnp.zeros((), jnp.int32),
            bad_data=jnp.zeros((), bool),
        )

    def predict(self, state, params, controls, dt, *, key=None):
        Q = params.Q.astype(state.mean.dtype)
        motion = self.motion

        def step(carry, inp):
            xv, Pvv, Phi = carry
            u, h = inp
            Fx, Fu = motion.jacobians(xv, u, h)
            xv = motion(xv, u, h)
            Pvv = Fx @ Pvv @ Fx.T + Fu @ Q @ Fu.T
            return (xv, Pvv, Fx @ Phi), None

        P = state.cov
        eye = jnp.eye(3, dtype=P.dtype)
        (xv, Pvv, Phi), _ = jax.lax.scan(step, (state.mean[:3], P[:3, :3], eye), (controls, dt))
        Pvm = Phi @ P[:3, 3:]  # the S steps folded into one O(n) update of the cross-covariance
        P = P.at[:3, :3].set(symmetrize(Pvv)).at[:3, 3:].set(Pvm).at[3:, :3].set(Pvm.T)
        bad = ~jnp.all(jnp.isfinite(controls)) | ~jnp.all(jnp.isfinite(dt)) | jnp.any(dt < 0)
        return eqx.tree_at(
            lambda s: (s.mean, s.cov, s.bad_data),
            state,
            (state.mean.at[:3].set(xv), P, state.bad_data | bad),
        )

    def update(self, state, params, meas, *, key=None):
        R = params.R.astype(state.mean.dtype)
        valid = meas.valid
        z = jnp.where(valid[:, None], meas.z, 0.0)
        bad = jnp.any(valid & ~self.sensor.is_valid(meas.z))
        state = eqx.tree_at(lambda s: s.bad_data, state, state.bad_data | bad)
        if self.heading_sensor:
            state = self._update_heading(state, meas.heading)

        # 1. Associate at the predicted state.
        zhat, Hv, Hf = self._predict_observations(state.mean)
        S = self._innovation_covariances(state.cov, Hv, Hf, R)
        nis_all, nd_all = individual_compatibility(self.sensor, z, zhat, S)
        if self.association == "jcbb":  # joint compatibility; discrete, as nearest neighbour
            assoc = jcbb(
                self.sensor,
                z,
                valid,
                jax.lax.stop_gradient(zhat),
                jax.lax.stop_gradient(Hv),
                jax.lax.stop_gradient(Hf),
                jax.lax.stop_gradient(state.cov),
                R,
                state.active,
                gate_accept=self.gate_accept,
                gate_new=self.gate_new,
            )
        elif self.association == "nn":  # discrete: chosen on the forward pass, fixed for gradients
            assoc = nearest_neighbour(
                jax.lax.stop_gradient(nis_all),
                jax.lax.stop_gradient(nd_all),
                state.active,
                valid,
                self.gate_accept,
                self.gate_new,
            )
        else:
            ids = meas.ids
            in_range = (ids >= 0) & (ids < self.capacity)
            j = jnp.clip(ids, 0, self.capacity - 1)
            assoc = jnp.where(state.active[j], j, NEW)
            assoc = jnp.where(valid & ~in_range, DROPPED, assoc)
            assoc = jnp.where(valid, assoc, INVALID)
        expected = expected_association(state.active, state.slot_id, meas.ids, valid)
        upd = assoc >= 0
        jsafe = jnp.where(upd, assoc, 0)
        nis = jnp.where(upd, jnp.take_along_axis(nis_all, jsafe[:, None], axis=1)[:, 0], 0.0)

        # 2. Update with the associated observations.
        if self.update_mode == "batch":
            mean, cov, loglik, white = self._joint_update(state.mean, state.cov, jsafe, z, upd, R)
        else:

            def seq(carry, inp):
                mean, cov, ll = carry
                jm, zm, um = inp
                mean, cov, l1, w1 = self._joint_update(mean, cov, jm[None], zm[None], um[None], R)
                return (mean, cov, ll + l1), w1[0]

            zero = jnp.zeros((), state.mean.dtype)
            (mean, cov, loglik), white = jax.lax.scan(
                seq, (state.mean, state.cov, zero), (jsafe, z, upd)
            )
        state = eqx.tree_at(lambda s: (s.mean, s.cov), state, (mean, cov))

        # 3. Augment the new landmarks, in slot order.
        # Known ids outside the capacity are dropped observations too: count them.
        n_out = jnp.sum(assoc == DROPPED).astype(state.dropped.dtype)
        state = eqx.tree_at(lambda s_: s_.dropped, state, state.dropped + n_out)
        state, assoc = self._augment(state, z, assoc, meas.ids, R)
        info = EKFInfo(nis=nis, assoc=assoc, expected=expected, loglik=loglik, whitened=white)
        return state, info

    # -- read-outs ----------------------------------------------------------------------------
    def pose_estimate(self, state):
        return state.mean[:3], state.cov[:3, :3]

    def map_estimate(self, state):
        N = self.capacity
        means = state.mean[3:].reshape(N, 2)
        idx = 3 + 2 * jnp.arange(N)[:, None] + jnp.arange(2)
        covs = state.cov[idx[:, :, None], idx[:, None, :]]
        return means, covs, state.active, state.slot_id

    def result(self, state):
        finite = jnp.all(jnp.isfinite(state.mean)) & jnp.all(jnp.isfinite(state.cov))
        r = RESULTS.where(state.dropped > 0, RESULTS.capacity_exceeded, RESULTS.successful)
        r = RESULTS.where(finite, r, RESULTS.nonfinite)
        return RESULTS.where(state.bad_data, RESULTS.invalid_data, r)

    # -- kernels ------------------------------------------------------------------------------
    def _predict_observations(self, mean):
        xv = mean[:3]
        m = mean[3:].reshape(self.capacity, 2)
        sensor = self.sensor

        def one(lm):
            Hv, Hf = sensor.jacobians(xv, lm)
            return sensor(xv, lm), Hv, Hf

        return jax.vmap(one)(m)

    def _innovation_covariances(self, P, Hv, Hf, R):
        """``S_j = H_j P H_j^T + R`` for every slot ``j`` (O(N))."""
        N = self.capacity
        idx = 3 + 2 * jnp.arange(N)[:, None] + jnp.arange(2)  # (N, 2)
        Pvv = P[:3, :3]
        Pvf = jnp.moveaxis(P[:3][:, idx], 1, 0)  # (N, 3, 2)
        Pff = P[idx[:, :, None], idx[:, None, :]]  # (N, 2, 2)
        cross = Hv @ Pvf @ jnp.swapaxes(Hf, -1, -2)
        S = Hv @ Pvv @ jnp.swapaxes(Hv, -1, -2) + cross + jnp.swapaxes(cross, -1, -2)
        return symmetrize(S + Hf @ Pff @ jnp.swapaxes(Hf, -1, -2) + R)

    def _joint_update(self, mean, cov, slots, z, upd, R):
        """One EKF update with ``k`` observations of the landmarks in ``slots`` where ``upd``,
        linearised at ``mean``; rows with ``upd == False`` are exact no-ops. Returns the new
        mean and covariance, ``log N(nu; 0, S)`` and the whitened innovations ``(k, 2)``.

        ``H`` is never formed: ``P H^T`` gathers the vehicle columns and each observed
        landmark's two columns (O(n k)); the covariance update is the rank-``2k`` downdate.
        """
        k = slots.shape[0]
        n = mean.shape[0]
        dtype = mean.dtype
        xv = mean[:3]
        lm = mean[3:].reshape(self.capacity, 2)[slots]
        sensor = self.sensor
        zhat = jax.vmap(sensor, (None, 0))(xv, lm)
        Hv, Hf = jax.vmap(sensor.jacobians, (None, 0))(xv, lm)
        mask = upd[:, None, None]
        Hv = jnp.where(mask, Hv, 0.0)
        Hf = jnp.where(mask, Hf, 0.0)
        nu = jnp.where(upd[:, None], sensor.residual(z, zhat), 0.0)
        cols = 3 + 2 * slots[:, None] + jnp.arange(2)  # (k, 2)

        def times_Ht(A):  # A H^T for A (r, n) -> (r, k, 2)
            return jnp.einsum("ra,mba->rmb", A[:, :3], Hv) + jnp.einsum(
                "rma,mba->rmb", A[:, cols], Hf
            )

        PHt = times_Ht(cov)  # (n, k, 2)
        HPHt = jnp.einsum("mab,bkc->makc", Hv, PHt[:3]) + jnp.einsum(
            "mab,mbkc->makc", Hf, PHt[cols]
        )
        eye2 = jnp.eye(2, dtype=dtype)
        Rk = jnp.where(mask, R, eye2)  # unit blocks keep unused rows out of S and the likelihood
        S = (
            HPHt.reshape(2 * k, 2 * k) + jsl.block_diag(*Rk)
            if k > 1
            else HPHt.reshape(2, 2) + Rk[0]
        )
        S = symmetrize(S)
        L = jnp.linalg.cholesky(S)
        PHt = PHt.reshape(n, 2 * k)
        W1 = jsl.solve_triangular(L, PHt.T, lower=True).T  # P H^T L^-T
        v = jsl.solve_triangular(L, nu.reshape(-1), lower=True)
        mean = mean + W1 @ v
        mean = mean.at[2].set(wrap_angle(mean[2]))
        if self.form == "cholesky":
            cov = cov - W1 @ W1.T
        else:  # Joseph: (I - K H) P (I - K H)^T + K R K^T, without forming I - K H
            K = jsl.solve_triangular(L, W1.T, lower=True, trans="T").T  # P H^T S^-1
            A = cov - K @ PHt.T
            AHt = times_Ht(A).reshape(n, 2 * k)
            Rblk = jsl.block_diag(*jnp.where(mask, R, 0.0)) if k > 1 else jnp.where(mask[0], R, 0.0)
            cov = A - AHt @ K.T + K @ Rblk @ K.T
        cov = symmetrize(cov)
        num = jnp.sum(upd).astype(dtype)
        loglik = -0.5 * (v @ v + 2 * jnp.sum(jnp.log(jnp.diagonal(L))) + 2 * num * _LOG_2PI)
        return mean, cov, loglik, v.reshape(k, 2)

    def _update_heading(self, state, heading):
        P = state.cov
        var = jnp.asarray(self.heading_std**2, P.dtype)
        s = P[2, 2] + var
        p = P[:, 2]
        nu = wrap_angle(heading - state.mean[2])
        mean = state.mean + p * (nu / s)
        mean = mean.at[2].set(wrap_angle(mean[2]))
        cov = symmetrize(P - jnp.outer(p, p) / s)
        return eqx.tree_at(lambda s_: (s_.mean, s_.cov), state, (mean, cov))

    def _augment(self, state, z, assoc, ids, R):
        N = self.capacity
        sensor = self.sensor
        known = self.association == "known"

        def one(carry, inp):
            mean, cov, active, slot_id, dropped = carry
            zm, am, idm = inp
            new = am == NEW
            s = (jnp.where(idm < N, idm, N) if known else jnp.sum(active)).astype(jnp.int32)
            fits = (s >= 0) & (s < N)
            do = new & fits
            s = jnp.clip(s, 0, N - 1)
            r0 = jnp.int32(3) + 2 * s
            xv = mean[:3]
            Gv, Gz = sensor.inverse_jacobians(xv, zm)
            rows = Gv @ cov[:3, :]  # P_fv and P_fm: full correlations
            Pff = Gv @ cov[:3, :3] @ Gv.T + Gz @ R @ Gz.T
            rows = jax.lax.dynamic_update_slice(rows, symmetrize(Pff), (jnp.int32(0), r0))
            rows = jnp.where(
                do, rows, jax.lax.dynamic_slice(cov, (r0, jnp.int32(0)), (2, cov.shape[1]))
            )
            cov = jax.lax.dynamic_update_slice(cov, rows, (r0, jnp.int32(0)))
            cov = jax.lax.dynamic_update_slice(cov, rows.T, (jnp.int32(0), r0))
            lm = jnp.where(do, sensor.inverse(xv, zm), jax.lax.dynamic_slice(mean, (r0,), (2,)))
            mean = jax.lax.dynamic_update_slice(mean, lm, (r0,))
            active = active.at[s].set(active[s] | do)
            slot_id = slot_id.at[s].set(jnp.where(do, idm, slot_id[s]))
            out = jnp.where(do, s, jnp.where(new, DROPPED, am))
            return (mean, cov, active, slot_id, dropped + (new & ~fits)), out

        carry = (state.mean, state.cov, state.active, state.slot_id, state.dropped)
        (mean, cov, active, slot_id, dropped), assoc_out = jax.lax.scan(one, carry, (z, assoc, ids))
        # Report augmented observations as NEW (not as the slot they created).
        assoc = jnp.where(assoc == NEW, jnp.where(assoc_out == DROPPED, DROPPED, NEW), assoc)
        state = EKFState(mean, cov, active, slot_id, dropped, state.bad_data)
        return state, assoc


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"EKFSLAM: {name} must be one of {choices}, got {value!r}")
