"""Data association with static shapes (the reference simulator's gates: accept below 4, new landmark above 25)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._misc import cholesky, solve_lower

# Association codes (non-negative values are landmark slots).
NEW = -1  # start a new landmark
DISCARDED = -2  # ambiguous: neither compatible nor clearly new
INVALID = -3  # empty observation slot
DROPPED = -4  # new landmark refused: capacity exceeded


def individual_compatibility(
    sensor, z: Float[Array, "M 2"], zhat: Float[Array, "N 2"], S: Float[Array, "N 2 2"]
) -> tuple[Float[Array, "M N"], Float[Array, "M N"]]:
    """NIS ``nu^T S^-1 nu`` and normalised distance ``NIS + ln det S`` of every observation
    against every landmark slot."""
    nu = jax.vmap(lambda zm: sensor.residual(zm, zhat))(z)  # (M, N, 2)
    if S.shape[-1] == 2:  # closed form: no batched LAPACK calls for M x N tiny matrices
        a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
        det = a * c - b * b
        n0, n1 = nu[..., 0], nu[..., 1]
        nis = (c * n0 * n0 - 2 * b * n0 * n1 + a * n1 * n1) / det
        logdet = jnp.log(det)
    else:
        L = cholesky(S)
        w = jax.vmap(lambda nm: jax.vmap(solve_lower)(L, nm))(nu)
        nis = jnp.sum(w * w, axis=-1)
        logdet = 2 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return nis, nis + logdet[None, :]


def nearest_neighbour(
    nis: Float[Array, "M N"],
    nd: Float[Array, "M N"],
    active: Bool[Array, " N"],
    valid: Bool[Array, " M"],
    gate_accept: float,
    gate_new: float,
) -> Int[Array, " M"]:
    """Nearest-neighbour association with individual compatibility gating.

    For each observation, among the mapped landmarks with NIS < `gate_accept` pick the smallest
    normalised distance; if there is none, start a new landmark only if the smallest NIS exceeds
    `gate_new` (or the map is empty), else discard. All observations are associated against the
    same (predicted) state, as in the reference simulator. `nis`, `nd` come from
    `individual_compatibility`.
    """
    inf = jnp.asarray(jnp.inf, nis.dtype)
    compatible = active[None, :] & (nis < gate_accept)
    best = jnp.argmin(jnp.where(compatible, nd, inf), axis=1).astype(jnp.int32)
    has = jnp.any(compatible, axis=1)
    min_nis = jnp.min(jnp.where(active[None, :], nis, inf), axis=1)
    decision = jnp.where(has, best, jnp.where(min_nis > gate_new, NEW, DISCARDED))
    return jnp.where(valid, decision, INVALID).astype(jnp.int32)


def expected_association(
    active: Bool[Array, " N"],
    slot_id: Int[Array, " N"],
    ids: Int[Array, " M"],
    valid: Bool[Array, " M"],
) -> Int[Array, " M"]:
    """The decision the true ids imply: the slot holding each observation's landmark, or `NEW`
    if it is not mapped yet (`INVALID` for empty slots or unknown ids)."""
    match = active[None, :] & (slot_id[None, :] == ids[:, None]) & (ids[:, None] >= 0)
    slot = jnp.argmax(match, axis=1).astype(jnp.int32)
    out = jnp.where(jnp.any(match, axis=1), slot, NEW)
    return jnp.where(valid & (ids >= 0), out, INVALID).astype(jnp.int32)


def compact_ids(ids) -> tuple:
    """Known association takes slot = id. Ids with holes (a log numbering its beacons 100,
    200, ... or 10**6) would need a slot for every number below the largest; this maps them to
    the slots ``0 .. U-1`` of the ``U`` distinct ids, in order.

    **Arguments:** `ids`: the observations' ids (any shape; ``-1``: unknown).

    **Returns:** ``(slots, table)``: `slots` like `ids` with each id replaced by its slot, and
    `table` ``(U,)`` the id of each slot (``table[slot]``); ``table is None`` (and `slots` is
    `ids`) where the ids are already ``0 .. U-1``.
    """
    import numpy as np

    a = np.asarray(ids)
    used = np.unique(a[a >= 0])
    if used.size == 0 or used[-1] == used.size - 1:
        return ids, None
    slots = np.where(a >= 0, np.searchsorted(used, a), -1).astype(a.dtype)
    return slots, used


def dense_ids(meas):
    """`meas` (a `jaxslam.Measurements`) with its ids on dense slots (`compact_ids`), and the
    table that maps a slot back to its id (``None`` where the ids were dense already), for
    known association."""
    import equinox as eqx
    import jax.numpy as jnp

    slots, table = compact_ids(meas.ids)
    if table is not None:
        meas = eqx.tree_at(lambda m: m.ids, meas, jnp.asarray(slots))
    return meas, table


def original_ids(slot_ids, table):
    """The data's own ids of slots `slot_ids` (``-1`` stays), given `dense_ids`' table."""
    import numpy as np

    if table is None:
        return slot_ids
    ids = np.asarray(slot_ids)
    return np.where(ids >= 0, table[np.maximum(ids, 0)], ids)
