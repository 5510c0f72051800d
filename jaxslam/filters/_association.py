"""Data association with static shapes (the reference simulator's gates: accept below 4, new
landmark above 25): the kernels, and the strategies the filters compose, one small final class
each:

- `Known`: the measurements' true ids (slot = id);
- `NearestNeighbour`: individual compatibility, the nearest compatible landmark;
- `JCBB`: joint compatibility branch and bound (Neira & Tardos 2001; `jaxslam.filters._jcbb`),
  which reads the joint covariance of the map (EKF-SLAM only).

`EKFSLAM(association=...)` and `FastSLAM(association=...)` take one of these or its name
(``"known"``, ``"nn"``, ``"jcbb"``, `ASSOCIATIONS`). A new strategy is one more subclass of
`AbstractAssociation` here. The association is discrete: it is decided on the forward pass and
held fixed for gradients.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import ClassVar

import equinox as eqx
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


def mixture_loglik(
    nd: Float[Array, "M N"],
    active: Bool[Array, " N"],
    valid: Bool[Array, " M"],
    log_clutter: Float[Array, ""] | float,
    obs_dim: int,
) -> Float[Array, ""]:
    """The log density of every valid observation of a scan under the predicted map, summed:
    ``sum_m log(kappa + sum_j N(z_m; zhat_j, S_j))`` over the mapped landmarks ``j``, where
    ``kappa = exp(log_clutter)`` is the density of an observation no mapped landmark explains
    (a new landmark or clutter). `nd` is `individual_compatibility`'s ``NIS + ln det S``, so
    ``log N = -nd/2 - obs_dim/2 ln(2 pi)``. Smooth in the noise: every landmark enters with
    its weight (the gates are implicit: a pairing at NIS 25 weighs ``e^-12.5``)."""
    on = active[None, :]
    logn = -0.5 * jnp.where(on, nd, 0.0) - 0.5 * obs_dim * math.log(2 * math.pi)
    logn = jnp.where(on, logn, -jnp.inf)  # double where: no NaN from unused slots' values
    clutter = jnp.broadcast_to(jnp.asarray(log_clutter, logn.dtype), logn.shape[:1] + (1,))
    per_obs = jax.nn.logsumexp(jnp.concatenate([logn, clutter], axis=1), axis=1)
    return jnp.sum(jnp.where(valid, per_obs, 0.0))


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


class AbstractAssociation(eqx.Module):
    """How each observation of a scan finds its landmark slot.

    `associate` returns, per observation slot, a landmark slot (``>= 0``) or one of the codes
    `NEW`, `DISCARDED`, `INVALID`, `DROPPED`; `new_slots` says where the observations marked
    `NEW` go; `slots_needed` how many leading slots the next update may touch (`EKFSLAM`'s
    leading blocks). Two class attributes declare what a strategy reads, so that a filter
    computes only that: `needs_compatibility` (the ``(M, N)`` NIS matrix of every observation
    against every slot, `individual_compatibility`) and `needs_joint` (the joint covariance of
    the map, which only EKF-SLAM has). `scan_loglik` is the strategy's likelihood of all the
    observations of a scan (what tuning maximises; the default suits any strategy).
    """

    name: ClassVar[str]
    needs_compatibility: ClassVar[bool] = True
    needs_joint: ClassVar[bool] = False

    def log_clutter(self, sensor) -> Float[Array, ""] | float | None:
        """``log kappa``: the log density of an observation that no mapped landmark explains
        (a new landmark or clutter): the strategy's `clutter_density` if it has one, else
        uniform over the sensor's footprint (``-log sensor.footprint()``); ``None`` where
        neither is defined."""
        density = getattr(self, "clutter_density", None)
        if density is not None:
            return math.log(density)
        footprint = sensor.footprint()
        return None if footprint is None else -jnp.log(footprint)  # may be traced

    @property
    def decisive_nis(self) -> float | None:
        """The NIS above which a pairing cannot change this strategy's decision (a gated
        strategy: its largest gate), so that a filter may skip the slots a coarse spatial test
        puts beyond it (FastSLAM's ``candidates``); ``None`` (default): every slot can matter."""
        return None

    def with_likelihood_gate(self, gate: float) -> AbstractAssociation:
        """This strategy with its gates at least `gate` (a gated strategy; others return
        themselves), for evaluating the likelihood (`jaxslam.tuning.innovation_nll`)."""
        return self

    def scan_loglik(
        self,
        sensor,
        loglik: Float[Array, ""],
        assoc: Int[Array, " M"],
        valid: Bool[Array, " M"],
        active: Bool[Array, " N"],
        nd: Float[Array, "M N"],
    ) -> Float[Array, ""]:
        """The log-likelihood of *all* the scan's valid observations under this association
        model, at the predicted state, for tuning (`jaxslam.tuning.innovation_nll`).
        `loglik`: the filter's joint innovation log-likelihood of the observations it updated
        with; `assoc`: the decisions (before augmentation: `NEW` marks the new landmarks);
        `nd`: `individual_compatibility`'s normalised distances.

        The default: `loglik`, times, for each valid observation not updated (discarded, new,
        dropped), the mixture of `mixture_loglik`: the Gaussian density of every mapped
        landmark plus ``kappa`` (`log_clutter`), the density of a new landmark or clutter. No
        observation drops out of it, so shrinking the noise cannot "explain" the data better
        by gating more of it away. NaN where ``kappa`` is undefined (`log_clutter` is
        ``None``; `jaxslam.tuning.innovation_nll` refuses such a filter by name)."""
        log_k = self.log_clutter(sensor)
        if log_k is None:
            return jnp.full_like(loglik, jnp.nan)
        rest = valid & (assoc < 0)  # discarded, new or dropped: no update explains them
        return loglik + mixture_loglik(nd, active, rest, log_k, sensor.obs_dim)

    @abc.abstractmethod
    def associate(
        self,
        sensor,
        z: Float[Array, "M d"],
        valid: Bool[Array, " M"],
        ids: Int[Array, " M"],
        active: Bool[Array, " N"],
        nis: Float[Array, "M N"] | None,
        nd: Float[Array, "M N"] | None,
        joint: tuple | None = None,
    ) -> Int[Array, " M"]:
        """The association of one scan at the predicted state. `nis`, `nd`: from
        `individual_compatibility` (``None`` where `needs_compatibility` is false); `joint`:
        ``(zhat, Hv, Hf, cov, R)`` (where `needs_joint`), as `jaxslam.filters._jcbb.jcbb`
        takes them."""

    def new_slots(
        self, active: Bool[Array, " N"], new: Bool[Array, " M"], ids: Int[Array, " M"]
    ) -> Int[Array, " M"]:
        """The slot each observation marked `NEW` fills (meaningful where `new`; ``>= N``: none
        left): the next free ones, in observation order."""
        n_new = new.astype(jnp.int32)
        return jnp.sum(active).astype(jnp.int32) + jnp.cumsum(n_new) - n_new

    def slots_needed(self, last, valid: Bool[Array, " M"], ids: Int[Array, " M"], capacity: int):
        """The leading slots the next update may touch, given the `last` active slot (1-based):
        one more per valid observation (each may start a landmark), at most `capacity`."""
        return jnp.minimum(last + jnp.sum(valid), capacity)


class Known(AbstractAssociation):
    """The measurements' true ids: slot = id, so ids must be ``< capacity`` (an id beyond it
    is `DROPPED`, and counted). An observation with id ``-1`` is of no landmark (a false
    alarm): `DISCARDED`."""

    name: ClassVar[str] = "known"
    needs_compatibility: ClassVar[bool] = False
    clutter_density: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        _check_density(type(self).__name__, self.clutter_density)

    def scan_loglik(self, sensor, loglik, assoc, valid, active, nd):
        """The joint innovation density of the re-observations (the ids fix the association)
        times ``kappa`` for each first sighting (a constant, left out where ``kappa`` is
        undefined: the noise does not enter it)."""
        log_k = self.log_clutter(sensor)
        if log_k is None:
            return loglik
        n_new = jnp.sum(valid & (assoc < 0)).astype(loglik.dtype)
        return loglik + n_new * log_k

    def associate(self, sensor, z, valid, ids, active, nis, nd, joint=None):
        N = active.shape[0]
        in_range = (ids >= 0) & (ids < N)
        j = jnp.clip(ids, 0, N - 1)
        assoc = jnp.where(active[j], j, NEW)
        assoc = jnp.where(valid & ~in_range, DROPPED, assoc)
        assoc = jnp.where(ids < 0, DISCARDED, assoc)  # a false alarm: no landmark to update
        return jnp.where(valid, assoc, INVALID).astype(jnp.int32)

    def new_slots(self, active, new, ids):
        N = active.shape[0]
        return jnp.where((ids >= 0) & (ids < N), ids, N).astype(jnp.int32)

    def slots_needed(self, last, valid, ids, capacity):
        top = jnp.where(ids < 0, 0, jnp.where(ids < capacity, ids + 1, capacity))
        return jnp.maximum(last, jnp.max(jnp.where(valid, top, 0)))


class _Gated(AbstractAssociation):
    """A strategy with the reference simulator's NIS gates: a pairing is compatible if its NIS
    is below `gate_accept`; an observation starts a new landmark only if its smallest NIS
    exceeds `gate_new` (or the map is empty); in between it is `DISCARDED`.

    Its likelihood of all observations is `AbstractAssociation.scan_loglik`'s, with
    ``kappa`` = `clutter_density` (default ``1 / sensor.footprint()``: uniform over the
    sensor's range and field of view); for tuning, `with_likelihood_gate` widens its gates.
    """

    gate_accept: float = eqx.field(static=True)
    gate_new: float = eqx.field(static=True)
    clutter_density: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        _check_gates(type(self).__name__, self.gate_accept, self.gate_new)
        _check_density(type(self).__name__, self.clutter_density)

    @property
    def decisive_nis(self) -> float:
        """``max(gate_accept, gate_new)``: a slot above both gates is neither compatible nor
        the smallest NIS that decides between `NEW` and `DISCARDED` (that test is strict)."""
        return max(self.gate_accept, self.gate_new)

    def with_likelihood_gate(self, gate):
        return dataclasses.replace(
            self, gate_accept=max(self.gate_accept, gate), gate_new=max(self.gate_new, gate)
        )


class NearestNeighbour(_Gated):
    """Nearest neighbour with individual compatibility gating (`nearest_neighbour`)."""

    name: ClassVar[str] = "nn"
    gate_accept: float = eqx.field(static=True, default=4.0, converter=float)
    gate_new: float = eqx.field(static=True, default=25.0, converter=float)

    def associate(self, sensor, z, valid, ids, active, nis, nd, joint=None):
        sg = jax.lax.stop_gradient
        return nearest_neighbour(sg(nis), sg(nd), active, valid, self.gate_accept, self.gate_new)


class JCBB(_Gated):
    """Joint compatibility branch and bound (`jaxslam.filters._jcbb.jcbb`, bounded search),
    on the joint covariance of the map: EKF-SLAM only."""

    name: ClassVar[str] = "jcbb"
    needs_joint: ClassVar[bool] = True
    gate_accept: float = eqx.field(static=True, default=4.0, converter=float)
    gate_new: float = eqx.field(static=True, default=25.0, converter=float)

    def associate(self, sensor, z, valid, ids, active, nis, nd, joint=None):
        from ._jcbb import jcbb

        sg = jax.lax.stop_gradient
        zhat, Hv, Hf, cov, R = joint
        return jcbb(
            sensor,
            z,
            valid,
            sg(zhat),
            sg(Hv),
            sg(Hf),
            sg(cov),
            R,
            active,
            gate_accept=self.gate_accept,
            gate_new=self.gate_new,
        )


ASSOCIATIONS = {"known": Known, "nn": NearestNeighbour, "jcbb": JCBB}
"""The association strategies by name (the filters' ``association`` option)."""


def scenario_defaults(scenario, capacity: int | None, kwargs: dict) -> int:
    """For a filter's `from_scenario`: the scenario's gates go into `kwargs` (unless the
    association is an object, whose gates are its own), and the capacity is returned:
    `capacity`, else the number of landmarks with known association (slot = id) or twice that
    (nearest neighbour may map spurious landmarks: headroom), plus, where the sensor sees
    false alarms, room for each to start a landmark (the Poisson total over the run's scans,
    to four standard deviations)."""
    association = kwargs.get("association", "nn")
    if not isinstance(association, AbstractAssociation):
        kwargs.setdefault("gate_accept", scenario.params["gate_accept"])
        kwargs.setdefault("gate_new", scenario.params["gate_new"])
    if capacity is not None:
        return capacity
    known = association == "known" or isinstance(association, Known)
    if known:
        return scenario.num_landmarks
    clutter = scenario.params.get("clutter_rate", 0.0) * scenario.num_epochs
    return 2 * scenario.num_landmarks + math.ceil(clutter + 4 * math.sqrt(clutter))


def _check_density(owner: str, density) -> None:
    if density is not None and not (math.isfinite(density) and density > 0):
        raise ValueError(f"{owner}: clutter_density must be finite and > 0, got {density}")


def _check_gates(owner: str, gate_accept, gate_new) -> None:
    if not 0 <= gate_accept <= gate_new:
        raise ValueError(
            f"{owner}: need 0 <= gate_accept <= gate_new, got {gate_accept}, {gate_new}"
        )


def make_association(
    owner: str,
    association: AbstractAssociation | str,
    gate_accept: float | None,
    gate_new: float | None,
    allowed: tuple[str, ...],
) -> AbstractAssociation:
    """The strategy a filter's ``association``, ``gate_accept`` and ``gate_new`` arguments
    name (`owner`: the filter, for the messages; `allowed`: the names it takes)."""
    gates = {
        k: v for k, v in (("gate_accept", gate_accept), ("gate_new", gate_new)) if v is not None
    }
    if isinstance(association, AbstractAssociation):
        if gates:
            raise ValueError(
                f"{owner}: the gates of an association object are its own; pass "
                f"{type(association).__name__}({', '.join(f'{k}=...' for k in gates)})"
            )
        strategy = association
    elif isinstance(association, str) and association in allowed:
        # checked for every name, known too (`from_scenario` passes the scenario's gates)
        _check_gates(owner, gates.get("gate_accept", 4.0), gates.get("gate_new", 25.0))
        cls = ASSOCIATIONS[association]
        strategy = cls(**gates) if issubclass(cls, _Gated) else cls()  # known: no gates
    else:
        raise ValueError(
            f"{owner}: association must be one of {allowed} or an AbstractAssociation, got "
            f"{association!r}"
        )
    return strategy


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
