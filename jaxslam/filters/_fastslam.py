"""FastSLAM 1.0 and 2.0 (Montemerlo et al. 2002, 2003; the tutorial's FastSLAM section): a
Rao-Blackwellised particle filter with a fixed
number of particles, a fixed landmark capacity and static shapes."""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Bool, Float, Int

from .._misc import symmetrize, wrap_angle
from .._solution import RESULTS
from ..models import AbstractMotionModel, RangeBearing
from ..sim import Scenario
from ._association import (
    DROPPED,
    NEW,
    AbstractAssociation,
    expected_association,
    individual_compatibility,
    make_association,
    scenario_defaults,
)
from ._base import AbstractFilter, batch_max
from ._proposal import (
    _LOG_2PI,
    PROPOSALS,
    AbstractProposal,
    _chol_jittered,
    _inv2,
    _jitter,
    _wrap_diff,
)
from ._resampling import RESAMPLERS, effective_sample_size, normalise_log_weights


class FastSLAMState(eqx.Module):
    """FastSLAM state of ``P`` particles with ``N`` landmark slots each.

    - `poses` ``(P, 3)``: each particle's pose ``(x, y, phi)``;
    - `pose_covs` ``(P, 3, 3)``: FastSLAM 2.0's predicted pose covariance, accumulated by
      `FastSLAM.predict` since the last update (zero after every update; unused by 1.0);
    - `log_weights` ``(P,)``: normalised log-weights (``logsumexp = 0``);
    - `means` ``(P, N, 2)``, `covs` ``(P, N, 2, 2)``: each particle's landmark EKFs; slot ``j``
      of particle ``i`` holds a landmark where ``active[i, j]``;
    - `slot_id` ``(P, N)``: the true id of the observation that created each slot (``-1`` when
      unknown), as `EKFState.slot_id`;
    - `origin` ``(P,)``: the initial particle each particle descends from (updated at every
      resampling; the number of distinct values is the number of surviving initial lineages);
    - `dropped`: observations that needed a new landmark but found no free slot (the largest
      count over the particles, summed over epochs); `bad_data`: invalid measurements seen;
    - `estimate` ``((3,), (3, 3))``: the weighted pose mean and covariance of the last update,
      taken after reweighting and *before* resampling (resampling adds variance and duplicates
      particles; the estimate is best read from the weighted set).
    """

    poses: Float[Array, "P 3"]
    pose_covs: Float[Array, "P 3 3"]
    log_weights: Float[Array, " P"]
    means: Float[Array, "P N 2"]
    covs: Float[Array, "P N 2 2"]
    active: Bool[Array, "P N"]
    slot_id: Int[Array, "P N"]
    origin: Int[Array, " P"]
    dropped: Int[Array, ""]
    bad_data: Bool[Array, ""]
    estimate: tuple[Float[Array, " 3"], Float[Array, "3 3"]]


class FastSLAMInfo(eqx.Module):
    """Per-epoch output of `FastSLAM.update`.

    `nis`, `assoc` and `expected` are those of the highest-weight particle after the update (the
    particle whose map `FastSLAM.map_estimate` returns), with the semantics of `EKFInfo`:

    - `nis` ``(M,)``: ``nu^T S^-1 nu`` of each updated observation against the particle's
      predicted observation (FastSLAM 1.0: ``S = H_f P_f H_f^T + R`` at the particle's pose;
      2.0: ``S = H_v P_pred H_v^T + H_f P_f H_f^T + R`` at its predicted pose), 0 elsewhere;
    - `assoc` ``(M,)``: the landmark slot updated by each observation, or `NEW`, `DISCARDED`,
      `INVALID`, `DROPPED`;
    - `expected` ``(M,)``: the decision the true ids imply;
    - `loglik`: ``log sum_i W_i w_i``, the log of the (previous-weight) mean incremental weight,
      i.e. the particle estimate of ``log p(z_k | z_{0:k-1})``;
    - `neff`: the effective sample size ``1 / sum w^2`` after reweighting, before resampling;
    - `resampled`: whether the particles were resampled (``neff < resample_threshold * P``);
    - `distinct_ancestors`: the number of distinct initial particles the current particles
      descend from (after resampling).
    """

    nis: Float[Array, " M"]
    assoc: Int[Array, " M"]
    expected: Int[Array, " M"]
    loglik: Float[Array, ""]
    neff: Float[Array, ""]
    resampled: Bool[Array, ""]
    distinct_ancestors: Int[Array, ""]


class FastSLAM(AbstractFilter):
    """FastSLAM 1.0 or 2.0 with ``P`` particles and ``N`` landmark slots per particle (static
    shapes for ``jit``/``vmap``; the particles are ``jax.vmap``-ed, so a Monte Carlo study can
    ``vmap`` the whole filter over runs).

    Weights are kept in log space. Each update associates per particle (known ids or nearest
    neighbour with the reference gates: every particle has its own hypothesis), draws the
    particle's pose from the proposal (1.0: the motion model, sampled in `predict`; 2.0: the
    locally optimal proposal conditioned on the re-observed landmarks), reweights, updates the
    re-observed landmarks' 2x2 EKFs (Joseph form), initialises new landmarks from the inverse
    observation and resamples when ``N_eff < resample_threshold * P``.
    """

    motion: AbstractMotionModel
    sensor: RangeBearing
    capacity: int = eqx.field(static=True)
    num_particles: int = eqx.field(static=True)
    proposal: AbstractProposal
    association: AbstractAssociation
    resample: Literal["systematic", "stratified", "multinomial", "residual"] = eqx.field(
        static=True
    )
    resample_threshold: float = eqx.field(static=True)
    resample_gradient: Literal["stop_gradient", "soft", "none"] = eqx.field(static=True)
    soft_alpha: float = eqx.field(static=True)
    candidates: int | None = eqx.field(static=True)

    def __init__(
        self,
        motion: AbstractMotionModel,
        sensor: RangeBearing,
        capacity: int,
        *,
        num_particles: int = 100,
        version: Literal[1, 2] | None = None,
        proposal: AbstractProposal | None = None,
        association: AbstractAssociation | Literal["nn", "known"] = "nn",
        resample: Literal["systematic", "stratified", "multinomial", "residual"] = "systematic",
        resample_threshold: float = 0.75,
        gate_accept: float | None = None,
        gate_new: float | None = None,
        resample_gradient: Literal["stop_gradient", "soft", "none"] = "stop_gradient",
        soft_alpha: float = 0.5,
        candidates: int | Literal["auto"] | None = "auto",
    ):
        """**Arguments:**

        - `motion`: the vehicle model (e.g. `jaxslam.Bicycle`).
        - `sensor`: the observation model (`jaxslam.RangeBearing`).
        - `capacity`: the number of landmark slots ``N`` of each particle (static).
        - `num_particles`: the number of particles ``P`` (static; the reference uses 100).
        - `version`: ``1`` (FastSLAM 1.0: the motion model is the proposal; each particle
          samples its own control noise ``N(0, Q)`` at every step, times
          ``motion.noise_scale(dt)`` where the motion model has one) or ``2`` (FastSLAM 2.0: the
          locally optimal proposal, with the pose covariance predicted through
          ``motion.jacobians``); default 2.
        - `proposal`: the proposal itself (`jaxslam.filters._proposal`: `MotionProposal()`,
          `OptimalProposal()`, or one's own `AbstractProposal`), in place of `version`.
        - `association`: a strategy (`jaxslam.filters._association`), per particle: `Known()`
          (the measurements' true ids; slot = id, so ids must be ``< capacity``, others are
          dropped and reported as `capacity_exceeded`) or `NearestNeighbour()` (individual
          compatibility), or their names ``"known"``, ``"nn"``. A strategy that reads the joint
          covariance of the map (`JCBB`) has none to read here: each particle's landmarks are
          independent.
        - `resample`: ``"systematic"``, ``"stratified"``, ``"multinomial"`` or ``"residual"``.
        - `resample_threshold`: resample when ``N_eff < resample_threshold * P``; in ``(0, 1]``
          (the reference: 0.75).
        - `gate_accept`, `gate_new`: with an association given by name, its NIS gates, as in
          `EKFSLAM`.
        - `resample_gradient`: how gradients pass resampling (the ancestor indices are
          discrete). ``"stop_gradient"`` (default; Scibior & Wood 2021): the forward pass is
          unchanged, and a resampled particle's log-weight is ``log w_a - stop_gradient(log
          w_a) - log P``, so the gradient of the log marginal-likelihood estimate
          (``info.loglik`` summed) is the score-function estimate through resampling plus the
          pathwise gradient through the proposal samples. ``"soft"`` (Karkus et al. 2018):
          ancestors drawn from ``q = soft_alpha W + (1 - soft_alpha) / P``, new weights
          ``W_a / q_a`` (this changes the forward pass: weights are not uniform after
          resampling). ``"none"``: weights reset to uniform, their gradient dropped (biased;
          for comparison).
        - `soft_alpha`: the mixing weight of soft resampling, in ``(0, 1]`` (1: plain
          resampling, no gradient through it).
        - `candidates`: with a gated association (nearest neighbour), how many landmark slots
          per particle a scan's association examines: those a coarse spatial test
          (`RangeBearing.could_match`) cannot rule out, in slot order. In an epoch where more
          than this many pass in some particle, every slot is examined. Either way the
          decisions are those of examining every slot (the test only skips slots whose NIS is
          certainly above both gates), so the estimates do not change; the cost per
          particle-epoch then follows the landmarks near the observations, not the capacity.
          ``"auto"`` (default): 64 where the capacity is at least 256, else every slot
          (``None``). Under a ``jax.vmap`` over runs whose axis is named `RUN_AXIS` (as
          `jaxslam.montecarlo`'s) the fallback is one decision for the batch; under an unnamed
          one it is a select that computes both ways.
        """
        if isinstance(capacity, bool) or not _is_int(capacity) or capacity < 1:
            raise ValueError(f"FastSLAM: capacity must be a positive integer, got {capacity!r}")
        if isinstance(num_particles, bool) or not _is_int(num_particles) or num_particles < 1:
            raise ValueError(
                f"FastSLAM: num_particles must be a positive integer, got {num_particles!r}"
            )
        if proposal is None:
            version = 2 if version is None else version
            if isinstance(version, bool) or not any(version == v for v in PROPOSALS):
                raise ValueError(f"FastSLAM: version must be 1 or 2, got {version!r}")
            proposal = PROPOSALS[version]()
        elif not isinstance(proposal, AbstractProposal):
            raise TypeError(
                f"FastSLAM: proposal must be an AbstractProposal, got {type(proposal).__name__}"
            )
        elif version is not None and version != proposal.version:
            raise ValueError(
                f"FastSLAM: version={version!r} and proposal={type(proposal).__name__}() "
                f"(FastSLAM {proposal.version}.0) disagree; pass one of them"
            )
        association = make_association(
            "FastSLAM", association, gate_accept, gate_new, ("nn", "known")
        )
        if association.needs_joint:
            raise ValueError(
                f"FastSLAM: association {association.name!r} reads the joint covariance of the "
                "map, which a particle's independent landmarks do not have"
            )
        _check_choice("resample", resample, tuple(RESAMPLERS))
        try:
            threshold = float(resample_threshold)
        except (TypeError, ValueError):
            threshold = math.nan
        if not 0.0 < threshold <= 1.0:
            raise ValueError(
                "FastSLAM: resample_threshold must be in (0, 1] (resample when "
                f"N_eff < threshold * num_particles), got {resample_threshold!r}"
            )
        self.motion = motion
        self.sensor = sensor
        self.capacity = int(capacity)
        self.num_particles = int(num_particles)
        self.proposal = proposal
        self.association = association
        self.resample = resample
        self.resample_threshold = threshold
        _check_choice("resample_gradient", resample_gradient, ("stop_gradient", "soft", "none"))
        if not 0.0 < float(soft_alpha) <= 1.0:
            raise ValueError(f"FastSLAM: soft_alpha must be in (0, 1], got {soft_alpha!r}")
        self.resample_gradient = resample_gradient
        self.soft_alpha = float(soft_alpha)
        if isinstance(candidates, str) and candidates == "auto":
            candidates = _AUTO_CANDIDATES if self.capacity >= 4 * _AUTO_CANDIDATES else None
        if candidates is not None and (
            isinstance(candidates, bool) or not _is_int(candidates) or candidates < 1
        ):
            raise ValueError(
                "FastSLAM: candidates must be a positive integer, 'auto' or None, got "
                f"{candidates!r}"
            )
        gated = candidates is not None and candidates < self.capacity
        gated = gated and association.needs_compatibility and association.decisive_nis is not None
        self.candidates = int(candidates) if gated else None

    @classmethod
    def from_scenario(cls, scenario: Scenario, capacity: int | None = None, **kwargs) -> FastSLAM:
        """The filter the reference simulator runs on `scenario` (its vehicle, sensor and gates);
        capacity defaults to the number of landmarks (known association) or twice that
        (nearest neighbour). Other keywords go to `FastSLAM`."""
        cap = scenario_defaults(scenario, capacity, kwargs)
        return cls(scenario.motion_model(), scenario.sensor(), cap, **kwargs)

    @property
    def needs_key(self) -> bool:
        return True

    @property
    def version(self) -> int:
        """1 (FastSLAM 1.0) or 2 (2.0): the proposal's (`jaxslam.filters._proposal`)."""
        return self.proposal.version

    # -- the triple ---------------------------------------------------------------------------
    def init(self, params, pose, pose_cov, *, key=None):
        """All particles start from ``N(pose, pose_cov)`` (exactly at `pose` without a key),
        with equal weights and empty maps."""
        P, N = self.num_particles, self.capacity
        pose = jnp.asarray(pose)
        dtype = pose.dtype if jnp.issubdtype(pose.dtype, jnp.floating) else _default_float()
        pose = pose.astype(dtype)
        pose_cov = jnp.asarray(pose_cov, dtype)
        poses = jnp.broadcast_to(pose, (P, 3))
        if key is not None:
            L = _chol_jittered(pose_cov, _jitter(pose_cov))
            L = jnp.where(jnp.all(pose_cov == 0), 0.0, L)  # a known start stays exact
            eps = jr.normal(key, (P, 3), dtype)
            poses = poses + eps @ L.T
            poses = poses.at[:, 2].set(wrap_angle(poses[:, 2]))
        return FastSLAMState(
            poses=poses,
            pose_covs=jnp.zeros((P, 3, 3), dtype),
            log_weights=jnp.full((P,), -math.log(P), dtype),
            means=jnp.zeros((P, N, 2), dtype),
            covs=jnp.zeros((P, N, 2, 2), dtype),
            active=jnp.zeros((P, N), bool),
            slot_id=jnp.full((P, N), -1, jnp.int32),
            origin=jnp.arange(P, dtype=jnp.int32),
            dropped=jnp.zeros((), jnp.int32),
            bad_data=jnp.zeros((), bool),
            estimate=_weighted_pose(poses, jnp.full((P,), -math.log(P), dtype)),
        )

    def predict(self, state, params, controls, dt, *, key=None):
        dtype = state.poses.dtype
        Q = params.Q.astype(dtype)
        controls = jnp.asarray(controls).astype(dtype)
        dt = jnp.asarray(dt).astype(dtype)
        bad = ~jnp.all(jnp.isfinite(controls)) | ~jnp.all(jnp.isfinite(dt)) | jnp.any(dt < 0)

        poses, pose_covs = self.proposal.predict(
            self.motion, state.poses, state.pose_covs, Q, controls, dt, key, self.num_particles
        )
        return eqx.tree_at(
            lambda s: (s.poses, s.pose_covs, s.bad_data),
            state,
            (poses, pose_covs, state.bad_data | bad),
        )

    def update(self, state, params, meas, *, key=None):
        if key is None:
            raise ValueError("FastSLAM.update samples and resamples: pass `key=`")
        P = self.num_particles
        dtype = state.poses.dtype
        R = params.R.astype(dtype)
        valid = meas.valid
        zraw = jnp.asarray(meas.z).astype(dtype)
        bad = jnp.any(valid & ~self.sensor.is_valid(zraw))
        z = jnp.where(valid[:, None], zraw, 0.0)
        ids = meas.ids.astype(jnp.int32)
        k_prop, k_res = jr.split(key)

        # 1. Associate each particle at its predicted pose: only the slots near the
        # observations, or every slot in an epoch where some particle has too many near.
        # (Only the (P, M) decisions leave the `cond`: the maps stay outside it.)
        sa = (state.poses, state.pose_covs, state.means, state.covs, state.active)
        associate = jax.vmap(self._associate, in_axes=(0,) * 5 + (None,) * 4 + (0,))
        if self.candidates is None:
            assoc, nis = associate(*sa, z, valid, ids, R, None)
        else:
            near, count = jax.vmap(self._candidate_slots, in_axes=(0,) * 5 + (None,) * 3)(
                *sa, z, valid, R
            )
            assoc, nis = jax.lax.cond(  # one decision for a batch of runs named RUN_AXIS
                batch_max(jnp.max(count)) > self.candidates,
                lambda: associate(*sa, z, valid, ids, R, None),
                lambda: associate(*sa, z, valid, ids, R, near),
            )
        # 2.-3. Draw the poses, update and augment the maps.
        per_particle = jax.vmap(self._particle_update, in_axes=(0,) * 8 + (None,) * 3)
        (poses, means, covs, active, slot_id, log_incr, assoc, n_drop) = per_particle(
            jr.normal(k_prop, (P, 3), dtype),
            state.poses,
            state.pose_covs,
            state.means,
            state.covs,
            state.active,
            state.slot_id,
            assoc,
            z,
            ids,
            R,
        )

        # Reweight (log space).
        lw_prev = state.log_weights
        lw = lw_prev + log_incr
        lse = jax.nn.logsumexp(lw)
        # log sum_i W_i w_i: the previous log-weights are normalised in value (after
        # stop-gradient resampling their gradient is what carries the resampling's score).
        loglik = lse
        lw = lw - lse
        neff = effective_sample_size(lw)
        best = jnp.argmax(lw).astype(jnp.int32)
        info_nis, info_assoc = nis[best], assoc[best]
        if not self.association.needs_compatibility:  # only the reported particle's NIS
            info_nis = self._known_nis(
                state.poses[best],
                state.pose_covs[best],
                state.means[best],
                state.covs[best],
                z,
                info_assoc,
                R,
            )
        info_expected = expected_association(state.active[best], state.slot_id[best], ids, valid)

        estimate = _weighted_pose(poses, lw)

        # Resample with static shapes: the identity selection when N_eff is large enough.
        do = neff < self.resample_threshold * P
        sg = jax.lax.stop_gradient
        if self.resample_gradient == "soft":
            a = self.soft_alpha
            log_q = jnp.logaddexp(math.log(a) + lw, math.log1p(-a) - math.log(P)) if a < 1 else lw
        else:
            log_q = lw
        anc = _best_first(RESAMPLERS[self.resample](k_res, sg(log_q)), best)
        anc = jnp.where(do, anc, jnp.arange(P, dtype=jnp.int32))
        # The maps are gathered only in an epoch that resamples (a single run's `cond` skips
        # the copy of P x N slots; under `vmap` it is a select of the two, as before).
        poses, means, covs, active, slot_id = jax.lax.cond(
            do,
            lambda t: jax.tree.map(lambda a: a[anc], t),
            lambda t: t,
            (poses, means, covs, active, slot_id),
        )
        origin = state.origin[anc]
        if self.resample_gradient == "stop_gradient":  # value -log P, gradient d log w_a
            lw_res = lw[anc] - sg(lw[anc]) - math.log(P)
        elif self.resample_gradient == "soft":  # importance weights W_a / q_a, normalised
            lw_res = lw[anc] - log_q[anc]
            lw_res = lw_res - jax.nn.logsumexp(lw_res)
        else:
            lw_res = jnp.full_like(lw, -math.log(P))
        lw = jnp.where(do, lw_res, lw[anc])
        distinct = jnp.sum(jnp.zeros(P, jnp.int32).at[origin].add(1) > 0).astype(jnp.int32)

        new_state = FastSLAMState(
            poses=poses,
            pose_covs=jnp.zeros_like(state.pose_covs),
            log_weights=lw,
            means=means,
            covs=covs,
            active=active,
            slot_id=slot_id,
            origin=origin,
            dropped=state.dropped + jnp.max(n_drop).astype(jnp.int32),
            bad_data=state.bad_data | bad,
            estimate=estimate,
        )
        info = FastSLAMInfo(
            nis=info_nis,
            assoc=info_assoc,
            expected=info_expected,
            loglik=loglik,
            neff=neff,
            resampled=do,
            distinct_ancestors=distinct,
        )
        return new_state, info

    # -- read-outs ----------------------------------------------------------------------------
    def pose_estimate(self, state):
        """The weighted particle mean (circular mean of the heading) and weighted covariance
        (heading differences wrapped) of the last update, before resampling."""
        return state.estimate

    def map_estimate(self, state):
        """The map ``(means, covs, active, slot_id)`` of the highest-weight particle."""
        b = jnp.argmax(state.log_weights)
        return state.means[b], state.covs[b], state.active[b], state.slot_id[b]

    def map_mixture(self, state) -> tuple[Array, Array, Array, Array]:
        """The weighted mixture of the particles' landmark estimates, slot by slot: ``(means
        (N, 2), covs (N, 2, 2), active (N,), slot_id (N,))``, where ``active`` marks slots active
        in a particle of positive weight, the moments are over those particles only, and
        ``slot_id`` is the highest-weight particle's. Meaningful with ``association="known"``
        (slot ``j`` is landmark ``j`` in every particle); with nearest neighbour the particles'
        slots need not correspond."""
        w = jnp.exp(normalise_log_weights(state.log_weights))
        wa = jnp.where(state.active, w[:, None], 0.0)  # (P, N)
        mass = jnp.sum(wa, axis=0)
        has = mass > 0
        safe = jnp.where(has, mass, 1.0)
        mean = jnp.einsum("pn,pnk->nk", wa, state.means) / safe[:, None]
        d = state.means - mean[None]
        spread = state.covs + d[..., :, None] * d[..., None, :]
        cov = jnp.einsum("pn,pnij->nij", wa, spread) / safe[:, None, None]
        mean = jnp.where(has[:, None], mean, 0.0)
        cov = jnp.where(has[:, None, None], symmetrize(cov), 0.0)
        b = jnp.argmax(state.log_weights)
        return mean, cov, has, state.slot_id[b]

    def result(self, state):
        lw = state.log_weights
        finite = (
            jnp.all(jnp.isfinite(state.poses))
            & jnp.all(jnp.isfinite(state.means))
            & jnp.all(jnp.isfinite(state.covs))
            & ~jnp.any(jnp.isnan(lw))
            & jnp.isfinite(jnp.max(lw))
        )
        r = RESULTS.where(state.dropped > 0, RESULTS.capacity_exceeded, RESULTS.successful)
        r = RESULTS.where(finite, r, RESULTS.nonfinite)
        return RESULTS.where(state.bad_data, RESULTS.invalid_data, r)

    # -- per-particle kernels -----------------------------------------------------------------
    def _associate(self, pose, pose_cov, means, covs, active, z, valid, ids, R, cand):
        """One particle's association at its predicted pose, and the NIS of each pairing (0
        where none; with known association 0 throughout: `update` computes the reported
        particle's). `cand` ``(K,)``: the slots to examine (`_candidate_slots`; ``N`` pads),
        or ``None``: every slot."""
        sensor = self.sensor
        N = self.capacity

        def predicted(m, C):
            Hv, Hf = sensor.jacobians(pose, m)
            S = self.proposal.innovation_covariance(Hf @ C @ Hf.T + R, Hv, pose_cov)
            return sensor(pose, m), symmetrize(S)

        if not self.association.needs_compatibility:  # (known: slot = id)
            assoc = self.association.associate(sensor, z, valid, ids, active, None, None)
            return assoc, jnp.zeros(z.shape[0], pose.dtype)
        if cand is None:
            seen_m, seen_C, seen = means, covs, active
        else:  # the candidate slots only: a sub-map in slot order
            c = jnp.minimum(cand, N - 1)
            seen_m, seen_C, seen = means[c], covs[c], active[c] & (cand < N)
        zhat, S = jax.vmap(predicted)(seen_m, seen_C)
        nis_all, nd_all = individual_compatibility(sensor, z, zhat, S)
        assoc = self.association.associate(sensor, z, valid, ids, seen, nis_all, nd_all)
        upd = assoc >= 0
        j = jnp.where(upd, assoc, 0)
        nis = jnp.where(upd, jnp.take_along_axis(nis_all, j[:, None], axis=1)[:, 0], 0.0)
        if cand is not None:  # sub-map positions -> slots
            assoc = jnp.where(upd, jnp.minimum(cand[j], N - 1), assoc)
        return assoc.astype(jnp.int32), nis

    def _particle_update(self, eps, pose, pose_cov, means, covs, active, slot_id, assoc, z, ids, R):
        """One particle's update given its association: draw the pose (FastSLAM 2.0, from the
        standard normal draw `eps`), reweight, update and augment the map. Returns the new
        particle, its log incremental weight, its reported associations and its number of
        dropped observations."""
        sensor = self.sensor
        n_bad_ids = jnp.sum(assoc == DROPPED).astype(jnp.int32)  # (known: ids beyond capacity)
        upd = assoc >= 0
        jsafe = jnp.where(upd, assoc, 0)

        # 2. Draw the pose.
        pose, log_ratio = self.proposal.sample(
            sensor, eps, pose, pose_cov, means, covs, z, jsafe, upd, R
        )

        # 3. Landmark updates (with the marginal likelihood) and new landmarks, in slot order.
        means, covs, active, slot_id, loglik, assoc, n_dropped = self._map_update(
            pose, means, covs, active, slot_id, z, assoc, ids, R
        )
        return (
            pose,
            means,
            covs,
            active,
            slot_id,
            loglik + log_ratio,
            assoc,
            n_dropped + n_bad_ids,
        )

    def _candidate_slots(self, pose, pose_cov, means, covs, active, z, valid, R):
        """The ``K = candidates`` slots of one particle's map that some valid observation
        could match (`RangeBearing.could_match` at the association's decisive NIS), in slot
        order, padded with ``N``; and how many there are (more than ``K``: some are left
        out, and the caller examines every slot)."""
        sg = jax.lax.stop_gradient
        gate = self.association.decisive_nis
        near = self.sensor.could_match(
            sg(pose), sg(pose_cov), sg(means), sg(covs), sg(z), sg(R), gate
        )
        mask = jnp.any(near & valid[:, None], axis=0) & active  # (N,)
        N = self.capacity
        (cand,) = jnp.nonzero(mask, size=self.candidates, fill_value=N)
        return cand.astype(jnp.int32), jnp.sum(mask, dtype=jnp.int32)

    def _known_nis(self, pose, pose_cov, means, covs, z, assoc, R):
        """``nu^T S^-1 nu`` of each re-observed landmark of one particle at its predicted pose
        (FastSLAM 1.0: ``S = H_f P_f H_f^T + R``; 2.0: plus ``H_v P_pred H_v^T``), 0 elsewhere."""
        sensor = self.sensor
        upd = assoc >= 0
        j = jnp.where(upd, assoc, 0)

        def one(zm, m, C):
            Hv, Hf = sensor.jacobians(pose, m)
            S = self.proposal.innovation_covariance(Hf @ C @ Hf.T + R, Hv, pose_cov)
            nu = sensor.residual(zm, sensor(pose, m))
            return nu @ _inv2(symmetrize(S))[0] @ nu

        nis = jax.vmap(one)(z, means[j], covs[j])
        return jnp.where(upd, nis, 0.0)

    def _map_update(self, pose, means, covs, active, slot_id, z, assoc, ids, R):
        """Sequentially over the observations: the 2x2 EKF update of the associated landmark
        (accumulating ``log N(nu; 0, H_f P_f H_f^T + R)``) or a new landmark in the next free
        slot (``known``: slot = id). Returns the map, the log-likelihood, the reported
        associations (augmented: `NEW`, no free slot: `DROPPED`) and the dropped count.

        The ``M`` target slots are gathered once, updated in that small working set (a write
        goes to every observation with the same target, so repeated targets see each other's
        updates in order) and scattered back once: an epoch touches ``M`` rows of the
        ``(N, ...)`` map, not all of it. New landmarks' initial estimates need no map and are
        computed outside the sequential loop."""
        sensor = self.sensor
        N = self.capacity
        dtype = pose.dtype
        upd = assoc >= 0
        new = assoc == NEW
        s = self.association.new_slots(active, new, ids)  # (meaningful where `new`)
        do_new = new & (s >= 0) & (s < N)
        t = jnp.clip(jnp.where(upd, assoc, s), 0, N - 1).astype(jnp.int32)
        writes = upd | do_new
        same = (t[:, None] == t[None, :]) & writes[None, :]  # (M, M): rows sharing a target

        def initialised(zm):  # a new landmark from the inverse observation (no map needed)
            _, Gz = sensor.inverse_jacobians(pose, zm)
            return sensor.inverse(pose, zm), symmetrize(Gz @ R @ Gz.T)

        def one(carry, inp):
            rows_m, rows_C, ll = carry
            zm, m_new, C_new, u, w, hit, k = inp
            m_upd, C_upd, l = _landmark_update(sensor, pose, rows_m[k], rows_C[k], zm, R)
            m_t = jnp.where(u, m_upd, m_new)
            C_t = jnp.where(u, C_upd, C_new)
            hit = hit & w
            rows_m = jnp.where(hit[:, None], m_t, rows_m)
            rows_C = jnp.where(hit[:, None, None], C_t, rows_C)
            return (rows_m, rows_C, ll + jnp.where(u, l, 0.0)), None

        M = z.shape[0]
        carry = (means[t], covs[t], jnp.zeros((), dtype))
        m_new, C_new = jax.vmap(initialised)(z)
        xs = (z, m_new, C_new, upd, writes, same, jnp.arange(M, dtype=jnp.int32))
        (rows_m, rows_C, ll), _ = jax.lax.scan(one, carry, xs)
        # Write back once, M rows scattered into the (N, ...) map (in place where XLA can):
        # each target from its last writer (all rows sharing a target are equal; the slot's id
        # is its last creator's, as in order), so no two writes hit one slot.
        later = jnp.arange(M)[None, :] > jnp.arange(M)[:, None]  # (M, M): m' after m
        last_write = writes & ~jnp.any(same & later, axis=1)
        created = (t[:, None] == t[None, :]) & do_new[None, :]
        last_new = do_new & ~jnp.any(created & later, axis=1)
        off = N + jnp.arange(M, dtype=jnp.int32)  # distinct out-of-bounds targets: dropped
        tw = jnp.where(last_write, t, off)
        tn = jnp.where(last_new, t, off)
        means = means.at[tw].set(rows_m, mode="drop", unique_indices=True)
        covs = covs.at[tw].set(rows_C, mode="drop", unique_indices=True)
        active = active.at[tn].set(True, mode="drop", unique_indices=True)
        slot_id = slot_id.at[tn].set(ids, mode="drop", unique_indices=True)
        n_drop = jnp.sum(new & ~do_new).astype(jnp.int32)
        out = jnp.where(new, jnp.where(do_new, NEW, DROPPED), assoc).astype(jnp.int32)
        return means, covs, active, slot_id, ll, out, n_drop


_AUTO_CANDIDATES = 64
"""``candidates="auto"``: this many, where the capacity is at least four times as many."""


def _weighted_pose(poses, log_weights):
    """Weighted mean (circular mean heading) and weighted covariance of particle poses."""
    w = jnp.exp(normalise_log_weights(log_weights))
    xy = w @ poses[:, :2]
    phi = jnp.arctan2(w @ jnp.sin(poses[:, 2]), w @ jnp.cos(poses[:, 2]))
    mean = jnp.concatenate([xy, phi[None]])
    d = poses - mean[None]
    d = d.at[:, 2].set(_wrap_diff(d[:, 2]))
    cov = jnp.einsum("p,pi,pj->ij", w, d, d)
    return mean, symmetrize(cov)


def _landmark_update(sensor, pose, m, C, z, R):
    """The 2x2 EKF update of one landmark from a known pose (Joseph form) and the marginal
    log-likelihood ``log N(nu; 0, S)``, ``S = H_f C H_f^T + R``."""
    _, Hf = sensor.jacobians(pose, m)
    nu = sensor.residual(z, sensor(pose, m))
    PHt = C @ Hf.T
    Sinv, logdet = _inv2(Hf @ PHt + R)
    K = PHt @ Sinv
    A = jnp.eye(2, dtype=C.dtype) - K @ Hf
    C_new = symmetrize(A @ C @ A.T + K @ R @ K.T)
    loglik = -0.5 * (nu @ Sinv @ nu) - 0.5 * logdet - _LOG_2PI
    return m + K @ nu, C_new, loglik


def _best_first(ancestors, best):
    """Swap the first copy of particle ``best`` (if any) to position 0: particle order does not
    matter, and after resampling (uniform weights, ``argmax = 0``) the highest-weight particle
    then still descends from the previous best one."""
    k = jnp.argmax(ancestors == best)
    a0, ak = ancestors[0], ancestors[k]
    return ancestors.at[0].set(ak).at[k].set(a0)


def _is_int(x) -> bool:
    try:
        return int(x) == x
    except (TypeError, ValueError):
        return False


def _default_float():
    return jnp.zeros(()).dtype


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"FastSLAM: {name} must be one of {choices}, got {value!r}")
