"""The filter interface: an init / predict / update triple of pure functions."""

from __future__ import annotations

import abc

import equinox as eqx
import jax
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from .._measurements import Measurements
from .._solution import RESULTS
from ..models import AbstractMotionModel, AbstractObservationModel, NoiseParams

RUN_AXIS = "runs"
"""The axis name of independent runs under ``vmap`` (``jax.vmap(..., axis_name=RUN_AXIS)``):
filters may take decisions for the whole batch over it, e.g. the `EKFSLAM` leading block."""


def batch_max(x: Array) -> Array:
    """The largest `x` over the batch when running under a ``vmap`` whose axis is named
    `RUN_AXIS` (``lax.pmax``; sharded over devices, a cross-device max), else `x` itself: a
    decision (a loop condition, a ``lax.switch`` branch) the whole batch then shares, where a
    batched one would make JAX evaluate every branch or iterate per run."""
    try:
        return jax.lax.pmax(x, RUN_AXIS)
    except NameError:  # no axis of that name: an unbatched call or an unnamed vmap
        return x


class AbstractFilter(eqx.Module):
    """A recursive Bayesian SLAM filter: the time update and the measurement update of the
    joint posterior over pose and map (the tutorial's eqs. 4-5), held in a filter-specific
    state pytree.

    A filter is three pure functions plus two read-outs. `jaxslam.run_filter` drives any filter
    over a `Measurements` pytree with one ``lax.scan``; the kernels are plain (not jitted) so
    users can compose them.

    What the driver, `jaxslam.montecarlo` and the replay read, besides the methods:

    - `motion`, `sensor`: the models (the sensor's ``obs_dim`` is the width of
      ``Measurements.z``); `capacity`: the number of landmark slots (static);
    - the info pytree `update` returns carries ``nis`` ``(M,)``, ``assoc`` ``(M,)`` (a slot,
      or `NEW`, `DISCARDED`, `INVALID`, `DROPPED`), ``expected`` ``(M,)`` (the decision the
      true ids imply) and ``loglik`` ``()``; the state carries ``dropped`` (new landmarks
      refused for lack of capacity).

    The optional hooks below (leading blocks, reverse-mode kernels) have defaults that
    switch them off.
    """

    motion: eqx.AbstractVar[AbstractMotionModel]
    sensor: eqx.AbstractVar[AbstractObservationModel]
    capacity: eqx.AbstractVar[int]

    @abc.abstractmethod
    def init(
        self,
        params: NoiseParams,
        pose: Float[Array, 3],
        pose_cov: Float[Array, "3 3"],
        *,
        key: PRNGKeyArray | None = None,
    ) -> PyTree:
        """The state before the first epoch: pose mean and covariance, an empty map.

        **Arguments:**

        - `params`: the filter's noise parameters.
        - `pose`, `pose_cov`: the initial pose estimate and its covariance.
        - `key`: randomness for filters that sample (ignored by the EKF).
        """

    @abc.abstractmethod
    def predict(
        self,
        state: PyTree,
        params: NoiseParams,
        controls: Float[Array, "S c"],
        dt: Float[Array, " S"],
        *,
        key: PRNGKeyArray | None = None,
    ) -> PyTree:
        """The time update over the ``S`` control steps of one epoch.

        **Arguments:**

        - `state`: the filter state.
        - `params`: the filter's noise parameters (control noise per step).
        - `controls`, `dt`: the (noisy) controls of each step and the step lengths.
        - `key`: randomness for filters that sample.

        **Returns:** the predicted state.
        """

    @abc.abstractmethod
    def update(
        self,
        state: PyTree,
        params: NoiseParams,
        meas: Measurements,
        *,
        key: PRNGKeyArray | None = None,
    ) -> tuple[PyTree, PyTree]:
        """The measurement update with one epoch's observations (association included).

        **Arguments:**

        - `state`: the predicted state.
        - `params`: the filter's noise parameters.
        - `meas`: one epoch of `Measurements` (no leading axis).
        - `key`: randomness for filters that sample or resample.

        **Returns:** ``(state, info)``: the updated state and a per-epoch information pytree
        (NIS, association decisions, log-likelihood, ...).
        """

    @abc.abstractmethod
    def pose_estimate(self, state: PyTree) -> tuple[Float[Array, 3], Float[Array, "3 3"]]:
        """The pose estimate ``(mean, covariance)`` used for metrics."""

    def pose_readout(self, state: PyTree) -> tuple[PyTree, tuple[Array, Array]]:
        """``(state, pose_estimate(state))``, as `run_filter` reads the pose every epoch. A
        filter whose kernels thread the state through every read (`EKFSLAM` in reverse mode)
        returns the state to go on with. Default: `state` itself."""
        return state, self.pose_estimate(state)

    @abc.abstractmethod
    def map_estimate(self, state: PyTree) -> tuple[Array, Array, Array, Array]:
        """The map ``(means (N, 2), covs (N, 2, 2), active (N,), true_ids (N,))``."""

    @abc.abstractmethod
    def result(self, state: PyTree) -> RESULTS:
        """The failure code of a (final) state: non-finite values, capacity exceeded, ..."""

    # Leading blocks (optional): filters whose cost grows with their landmark capacity and
    # whose empty slots are exact zeros may let `run_filter` run on a prefix of the slots.
    def leading_blocks(self) -> tuple[int, ...]:
        """Capacities of the smaller leading blocks `run_filter` may grow the state through
        (ascending, below the capacity); ``()``: none."""
        return ()

    def restricted(self, slots: int) -> AbstractFilter:
        """This filter with only the leading `slots` landmark slots."""
        raise NotImplementedError

    def resize_state(self, state: PyTree, slots: int) -> PyTree:
        """`state` on the leading `slots` slots (cut, or padded with empty slots)."""
        raise NotImplementedError

    def slots_needed(self, state: PyTree, meas: Measurements) -> Array:
        """How many leading slots the next update of `state` with `meas` must see."""
        raise NotImplementedError

    # Reverse mode (optional): a filter may run other kernels for reverse-mode derivatives.
    def for_reverse_mode(self) -> AbstractFilter:
        """This filter as `run_filter` runs it for reverse-mode differentiation (a run with
        ``checkpoint_every``): the same values, e.g. from kernels with hand-written reverse
        rules and no forward mode. Default: itself."""
        return self

    def pack_state(self, state: PyTree) -> PyTree:
        """`state` as `run_filter` holds it between rematerialisation segments, where reverse
        mode stores it (e.g. a symmetric covariance as its upper triangle); `unpack_state`
        inverts it. Default: `state` itself."""
        return state

    def unpack_state(self, packed: PyTree) -> PyTree:
        """The inverse of `pack_state`."""
        return packed

    def exposed(self, state: PyTree) -> PyTree:
        """`state` as handed to code outside the filter's own kernels (`run_filter`'s final
        state and saved states): its value; kernels whose reverse rules assume a structured
        cotangent (e.g. a symmetric covariance's) restore that structure here. Default:
        `state` itself."""
        return state

    def check_data(self, data: Measurements) -> None:
        """Filter-specific eager checks of a run's `Measurements` (shapes are static), raising
        an error that names the problem; called by `run_filter`. Default: nothing."""

    @property
    def needs_key(self) -> bool:
        """Whether `predict`/`update` draw random numbers (then `run_filter` needs a key)."""
        return False
