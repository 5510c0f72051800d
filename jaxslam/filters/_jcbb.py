"""Joint compatibility branch and bound (JCBB; Neira & Tardos, IEEE T-RA 17(6), 2001) with
static shapes: a bounded depth-first search in one ``lax.while_loop``, so it compiles under
``jit`` and ``vmap``.

Individual nearest neighbour judges each observation alone against its own innovation
covariance. But all the innovations of one scan share the vehicle's pose error, so they are
correlated: JCBB looks for the largest set of pairings (observation, landmark) that is *jointly*
compatible, ``D^2 = nu_H^T S_H^-1 nu_H < chi2_{2k}(p)`` with ``S_H = H_H P H_H^T + R_H`` the joint
innovation covariance of the ``k`` pairings, each landmark used at most once; among hypotheses
with as many pairings, the one with the smallest ``D^2``. With clutter and close landmarks this
rejects pairings that are individually plausible but inconsistent with the rest of the scan.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._misc import cholesky, solve_lower, symmetrize
from ..metrics import chi2_ppf
from ._association import DISCARDED, INVALID, NEW


class JCBBResult(eqx.Module):
    """What `jcbb_search` found.

    - `assoc` ``(M,)``: the association (codes of `jaxslam.filters.nearest_neighbour`: slot
      ``>= 0``, `NEW`, `DISCARDED`, `INVALID`);
    - `pairings`: the number of paired observations of the best hypothesis;
    - `joint_nis`: its joint NIS ``D^2`` (``2 * pairings`` degrees of freedom);
    - `iterations`: search steps taken (one candidate evaluated per step);
    - `complete`: whether the search finished (False: `max_iters` was hit and the best
      hypothesis found so far is returned).
    """

    assoc: Int[Array, " M"]
    pairings: Int[Array, ""]
    joint_nis: Float[Array, ""]
    iterations: Int[Array, ""]
    complete: Bool[Array, ""]


def joint_innovation_blocks(
    Hv: Float[Array, "P 2 3"],
    Hf: Float[Array, "P 2 2"],
    slots: Int[Array, " P"],
    cov: Float[Array, "n n"],
) -> Float[Array, "P P 2 2"]:
    """``H_p P H_q^T`` for every pair of candidate pairings ``p, q`` (each the observation of
    landmark slot ``slots[p]`` with Jacobians ``Hv[p]``, ``Hf[p]``), from the EKF covariance
    ``cov`` of the state ``(x, y, phi, m_0x, m_0y, ...)`` (``R`` not included). Gathers only the
    vehicle block, the candidates' vehicle-landmark columns and their landmark-landmark blocks:
    ``O(P^2)``, independent of the state size."""
    cols = 3 + 2 * slots[:, None] + jnp.arange(2)  # (P, 2)
    Pvv = cov[:3, :3]
    Pvf = cov[:3][:, cols]  # (3, P, 2)
    Pff = cov[cols[:, :, None, None], cols[None, None, :, :]]  # (P, 2, P, 2)
    t1 = jnp.einsum("pab,bc,qdc->pqad", Hv, Pvv, Hv)
    t2 = jnp.einsum("pab,bqc,qdc->pqad", Hv, Pvf, Hf)  # Hv_p P_{v f_q} Hf_q^T
    t3 = jnp.swapaxes(jnp.swapaxes(t2, 0, 1), 2, 3)  # Hf_p P_{f_p v} Hv_q^T
    t4 = jnp.einsum("pab,pbqc,qdc->pqad", Hf, Pff, Hf)
    return t1 + t2 + t3 + t4


def _chol2(S):
    """Lower Cholesky factor of a 2x2 matrix (NaN if not positive definite)."""
    a = S[0, 0]
    l00 = jnp.sqrt(a)
    l10 = S[1, 0] / l00
    l11 = jnp.sqrt(S[1, 1] - l10 * l10)
    z = jnp.zeros_like(a)
    return jnp.stack([jnp.stack([l00, z]), jnp.stack([l10, l11])])


def _solve_lower2(L, b):
    y0 = b[0] / L[0, 0]
    return jnp.stack([y0, (b[1] - L[1, 0] * y0) / L[1, 1]])


def jcbb_search(
    sensor,
    z: Float[Array, "M 2"],
    valid: Bool[Array, " M"],
    zhat: Float[Array, "N 2"],
    Hv: Float[Array, "N 2 3"],
    Hf: Float[Array, "N 2 2"],
    cov: Float[Array, "n n"],
    R: Float[Array, "2 2"],
    active: Bool[Array, " N"],
    *,
    gate_accept: float = 4.0,
    gate_new: float = 25.0,
    joint_confidence: float | None = None,
    max_candidates: int = 4,
    max_iters: int = 1000,
    exhaustive_ties: bool = False,
) -> JCBBResult:
    """JCBB data association for one scan of an EKF-SLAM filter.

    **Arguments** (all at the predicted state; ``N`` landmark slots, ``M`` observation slots):

    - `sensor`: the observation model (for `residual`, which wraps the bearing).
    - `z`, `valid`: the scan's observations and which slots hold one.
    - `zhat`, `Hv`, `Hf`: the predicted observation of every slot and its Jacobians w.r.t. the
      pose and the landmark (as `EKFSLAM._predict_observations` returns them).
    - `cov`: the full EKF covariance ``(3 + 2N, 3 + 2N)``; the joint innovation covariance of any
      hypothesis is assembled from its pieces (`joint_innovation_blocks`).
    - `R`: the observation noise covariance.
    - `active`: which slots hold a landmark.
    - `gate_accept`: individual compatibility gate (NIS) for a candidate pairing, as in nearest
      neighbour.
    - `gate_new`: an unpaired observation starts a new landmark only if its smallest NIS exceeds
      this (or the map is empty), else it is `DISCARDED`; as in nearest neighbour.
    - `joint_confidence`: the joint test ``D^2 < chi2_{2k}(joint_confidence)`` for ``k``
      pairings; default ``chi2_cdf(gate_accept, 2)``, so a single pairing passes exactly when it
      is individually compatible.
    - `max_candidates`: per observation, only the `max_candidates` individually compatible
      landmarks of smallest normalised distance ``NIS + ln det S`` are branched on (static).
    - `max_iters`: bound on the search steps (may be traced); the best hypothesis found so far is
      returned when it is hit (`JCBBResult.complete` is False). The first hypothesis, reached
      after at most ``M (max_candidates + 1)`` steps, is the greedy nearest-neighbour one made
      unique and jointly compatible.
    - `exhaustive_ties`: as published (False), the branch that leaves an observation unpaired
      is explored only if it could give strictly more pairings, and among hypotheses with as
      many pairings the smallest ``D^2`` *seen* wins. True also explores it where it could tie
      with a smaller ``D^2``, so the result has the smallest ``D^2`` of all hypotheses with the
      most pairings (a longer search).

    **Returns:** a `JCBBResult`.
    """
    M = z.shape[0]
    N = zhat.shape[0]
    K = int(min(max_candidates, N))
    if K < 1:
        raise ValueError(f"jcbb: max_candidates must be >= 1, got {max_candidates}")
    if isinstance(max_iters, int | float) and not max_iters >= 1:  # may also be traced
        raise ValueError(f"jcbb: max_iters must be >= 1, got {max_iters}")
    if not 0 <= gate_accept <= gate_new:
        raise ValueError(f"jcbb: need 0 <= gate_accept <= gate_new, got {gate_accept}, {gate_new}")
    conf = 1.0 - math.exp(-gate_accept / 2.0) if joint_confidence is None else joint_confidence
    if not 0.0 < conf < 1.0:
        raise ValueError(f"jcbb: joint_confidence must be in (0, 1), got {joint_confidence}")
    dtype = cov.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    # Joint thresholds by number of pairings k (index 0 unused).
    thr = jnp.asarray([0.0] + [chi2_ppf(conf, 2 * k) for k in range(1, M + 1)], dtype)

    # -- individual compatibility and candidates -----------------------------------------------
    nu_all = jax.vmap(lambda zi: sensor.residual(zi, zhat))(z)  # (M, N, 2)
    idx = 3 + 2 * jnp.arange(N)[:, None] + jnp.arange(2)
    Pvv = cov[:3, :3]
    Pvf = jnp.moveaxis(cov[:3][:, idx], 1, 0)  # (N, 3, 2)
    Pff = cov[idx[:, :, None], idx[:, None, :]]  # (N, 2, 2)
    cross = Hv @ Pvf @ jnp.swapaxes(Hf, -1, -2)
    S_ind = Hv @ Pvv @ jnp.swapaxes(Hv, -1, -2) + cross + jnp.swapaxes(cross, -1, -2)
    S_ind = symmetrize(S_ind + Hf @ Pff @ jnp.swapaxes(Hf, -1, -2) + R)
    L_ind = cholesky(S_ind)
    w = jax.vmap(lambda nm: jax.vmap(solve_lower)(L_ind, nm))(nu_all)
    nis = jnp.sum(w * w, axis=-1)  # (M, N)
    logdet = 2 * jnp.sum(jnp.log(jnp.diagonal(L_ind, axis1=-2, axis2=-1)), axis=-1)
    ok = valid[:, None] & active[None, :] & (nis < gate_accept)
    score = jnp.where(ok, nis + logdet[None, :], inf)
    neg, cand = jax.lax.top_k(-score, K)  # ascending normalised distance
    cand = cand.astype(jnp.int32)
    cand_ok = jnp.isfinite(neg)  # (M, K), compatible candidates first
    ncand = jnp.sum(cand_ok, axis=1).astype(jnp.int32)

    # -- the candidate pairings' joint innovation covariance -----------------------------------
    P = M * K
    slots_p = cand.reshape(P)
    obs_p = jnp.repeat(jnp.arange(M), K)
    blocks = joint_innovation_blocks(Hv[slots_p], Hf[slots_p], slots_p, cov)
    same = (obs_p[:, None] == obs_p[None, :])[:, :, None, None]
    S_pairs = blocks + jnp.where(same, R, 0.0)  # (P, P, 2, 2)
    nu_p = jnp.take_along_axis(nu_all, cand[:, :, None], axis=1).reshape(P, 2)

    # Levels of the search tree: observations with candidates first (stable order).
    pairable = ncand > 0
    order = jnp.argsort(~pairable, stable=True).astype(jnp.int32)
    nlev = jnp.sum(pairable).astype(jnp.int32)
    lev_ncand = ncand[order]

    two = 2 * M
    eye2 = jnp.eye(2, dtype=dtype)
    lvl = jnp.arange(M)

    def cond(s):
        return ~s["done"] & (s["iters"] < max_iters)

    def body(s):
        d = s["d"]
        o = s["opt"][d]
        i = order[d]
        nc = lev_ncand[d]
        prev_pairs = jnp.where(d > 0, s["npair"][jnp.maximum(d - 1, 0)], 0)
        prev_d2 = jnp.where(d > 0, s["d2"][jnp.maximum(d - 1, 0)], 0.0)
        remaining = nlev - d - 1
        best_pairs, best_d2 = s["best_pairs"], s["best_d2"]
        is_pair = o < nc
        is_null = o == nc
        exhausted = (o > nc) | (prev_pairs + 1 + remaining < best_pairs)  # nothing here can win

        # Evaluate the pairing (i, candidate o).
        oc = jnp.clip(o, 0, K - 1)
        p = i * K + oc
        j = cand[i, oc]
        below = lvl < d
        paired_below = below & (s["pidx"] >= 0)
        used = jnp.any(paired_below & (s["slot"] == j))
        pid = jnp.where(paired_below, s["pidx"], 0)
        srow = jnp.where(paired_below[:, None, None], S_pairs[p, pid], 0.0)  # (M, 2, 2)
        srow = jnp.moveaxis(srow, 1, 0).reshape(2, two)  # S between p and the levels below
        Lmat = s["L"]
        wv = solve_lower(Lmat, srow.T).T  # srow L^-T, (2, 2M)
        maskc = jnp.repeat(below, 2)
        wv = jnp.where(maskc[None, :], wv, 0.0)
        yv = jnp.where(maskc, s["y"], 0.0)
        schur = symmetrize(S_pairs[p, p] - wv @ wv.T)
        l = _chol2(schur)
        y_new = _solve_lower2(l, nu_p[p] - wv @ yv)
        d2_pair = prev_d2 + jnp.sum(y_new * y_new)
        pair_ok = (
            is_pair
            & ~used
            & jnp.isfinite(d2_pair)
            & (d2_pair < thr[jnp.minimum(prev_pairs + 1, M)])
            & ~((prev_pairs + 1 + remaining == best_pairs) & (d2_pair >= best_d2))
        )
        if exhaustive_ties:  # the star node also where it could tie with a smaller D^2
            null_ok = is_null & ~(
                (prev_pairs + remaining < best_pairs)
                | ((prev_pairs + remaining == best_pairs) & (prev_d2 >= best_d2))
            )
        else:  # Neira & Tardos: the star node only if it could give strictly more pairings
            null_ok = is_null & (prev_pairs + remaining > best_pairs)
        accept = ~exhausted & (pair_ok | null_ok)
        take_pair = accept & is_pair

        # The new level's rows of L and y (identity / zero for the null option).
        row = jnp.where(take_pair, wv, 0.0)
        row = jax.lax.dynamic_update_slice(
            row, jnp.where(take_pair, l, eye2), (jnp.int32(0), 2 * d)
        )
        L_new = jax.lax.dynamic_update_slice(Lmat, row, (2 * d, jnp.int32(0)))
        y_lvl = jnp.where(take_pair, y_new, 0.0)
        y_upd = jax.lax.dynamic_update_slice(s["y"], y_lvl, (2 * d,))
        d2_lvl = jnp.where(take_pair, d2_pair, prev_d2)
        np_lvl = prev_pairs + take_pair.astype(jnp.int32)
        leaf = accept & (d + 1 >= nlev)
        better = leaf & ((np_lvl > best_pairs) | ((np_lvl == best_pairs) & (d2_lvl < best_d2)))
        pidx_new = s["pidx"].at[d].set(jnp.where(take_pair, p, -1))
        slot_new = s["slot"].at[d].set(jnp.where(take_pair, j, -1))

        descend = accept & ~leaf
        backtrack = exhausted
        opt = s["opt"]
        # advance: on reject or leaf stay at d and try the next option; on descend go to d+1
        opt_stay = opt.at[d].add(1)
        dn = jnp.minimum(d + 1, M - 1)
        opt_desc = opt.at[dn].set(0)
        dp = jnp.maximum(d - 1, 0)
        opt_back = opt.at[d].set(0).at[dp].add(1)
        opt_next = jnp.where(backtrack, opt_back, jnp.where(descend, opt_desc, opt_stay))
        d_next = jnp.where(backtrack, d - 1, jnp.where(descend, d + 1, d))
        keep = ~accept  # rejected or exhausted: level state unchanged
        return {
            "d": jnp.maximum(d_next, 0),
            "opt": opt_next,
            "L": jnp.where(keep, Lmat, L_new),
            "y": jnp.where(keep, s["y"], y_upd),
            "d2": jnp.where(keep, s["d2"], s["d2"].at[d].set(d2_lvl)),
            "npair": jnp.where(keep, s["npair"], s["npair"].at[d].set(np_lvl)),
            "pidx": jnp.where(keep, s["pidx"], pidx_new),
            "slot": jnp.where(keep, s["slot"], slot_new),
            "best_pidx": jnp.where(better, pidx_new, s["best_pidx"]),
            "best_pairs": jnp.where(better, np_lvl, best_pairs),
            "best_d2": jnp.where(better, d2_lvl, best_d2),
            "iters": s["iters"] + 1,
            "done": backtrack & (d == 0),
        }

    state = {
        "d": jnp.zeros((), jnp.int32),
        "opt": jnp.zeros(M, jnp.int32),
        "L": jnp.eye(two, dtype=dtype),
        "y": jnp.zeros(two, dtype),
        "d2": jnp.zeros(M, dtype),
        "npair": jnp.zeros(M, jnp.int32),
        "pidx": jnp.full(M, -1, jnp.int32),
        "slot": jnp.full(M, -1, jnp.int32),
        "best_pidx": jnp.full(M, -1, jnp.int32),
        "best_pairs": jnp.zeros((), jnp.int32),
        "best_d2": inf,
        "iters": jnp.zeros((), jnp.int32),
        "done": nlev == 0,
    }
    out = jax.lax.while_loop(cond, body, state)

    # Back to observation order; unpaired observations: new, discarded or invalid.
    best = out["best_pidx"]  # per level
    by_obs = jnp.full(M, -1, jnp.int32).at[order].set(jnp.where(lvl < nlev, best, -1))
    slot = jnp.where(by_obs >= 0, slots_p[jnp.maximum(by_obs, 0)], -1)
    min_nis = jnp.min(jnp.where(active[None, :], nis, inf), axis=1)
    unpaired = jnp.where(min_nis > gate_new, NEW, DISCARDED)
    assoc = jnp.where(slot >= 0, slot, unpaired)
    assoc = jnp.where(valid, assoc, INVALID).astype(jnp.int32)
    pairs = jnp.where(nlev == 0, 0, out["best_pairs"]).astype(jnp.int32)
    d2 = jnp.where(pairs > 0, out["best_d2"], 0.0)
    return JCBBResult(
        assoc=assoc,
        pairings=pairs,
        joint_nis=d2,
        iterations=out["iters"],
        complete=out["done"],
    )


def jcbb(sensor, z, valid, zhat, Hv, Hf, cov, R, active, **kwargs) -> Int[Array, " M"]:
    """JCBB association vector (slot ``>= 0``, `NEW`, `DISCARDED`, `INVALID`): `jcbb_search`
    with the same arguments, returning only `JCBBResult.assoc`."""
    return jcbb_search(sensor, z, valid, zhat, Hv, Hf, cov, R, active, **kwargs).assoc
