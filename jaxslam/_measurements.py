"""`Measurements`: what a filter reads. The simulator (`jaxslam.sim`), the log readers
(`jaxslam.data`) and the filters (`jaxslam.filters`) all stand on it, so it lives below them."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Bool, Float, Int


class Measurements(eqx.Module):
    """What a filter sees, one row per observation epoch (leading axis ``K``).

    - `controls` ``(K, S, c)``: the noisy controls of the ``S`` steps before each epoch;
    - `dt` ``(K, S)``: the length of each of those steps (s);
    - `z` ``(K, M, d)``: observations in ``M`` padded slots, ``d`` the sensor's `obs_dim`
      (2 for range-bearing: range, bearing);
    - `valid` ``(K, M)``: which slots hold an observation;
    - `ids` ``(K, M)``: true landmark id of each observation (``-1`` where unknown or invalid);
    - `heading` ``(K,)``: a heading measurement (used only with the known-heading sensor).
    """

    controls: Float[Array, "*K S c"]
    dt: Float[Array, "*K S"]
    z: Float[Array, "*K M d"]
    valid: Bool[Array, "*K M"]
    ids: Int[Array, "*K M"]
    heading: Float[Array, "*K"]

    @property
    def num_epochs(self) -> int:
        return int(self.z.shape[-3])
