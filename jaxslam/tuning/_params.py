"""The tunable parameters: one pytree, and the spec of which leaves a fit moves."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PyTree

from ..filters import EKFSLAM
from ..models import NoiseParams
from ..models._bias import RangeBias, SpeedCalibration, SteeringBias


class ModelParams(eqx.Module):
    """Everything `fit` can tune, as one pytree.

    - `noise`: the `NoiseParams` (log standard deviations);
    - `wheelbase`: the bicycle's wheelbase in metres (``None`` for models without one);
    - `steering_bias`: the constant steering offset of the controls (radians, see
      `SteeringBias`);
    - `range_bias`: the constant range offset of the observations (metres, see `RangeBias`);
    - `speed_scale`, `speed_bias`: the odometry's scale error and offset on the speed
      (`SpeedCalibration`: ``v_measured = speed_scale v_true + speed_bias``).

    Choose the tuned leaves with an equinox filter spec (see `fit`).
    """

    noise: NoiseParams
    wheelbase: Float[Array, ""] | None
    steering_bias: Float[Array, ""]
    range_bias: Float[Array, ""]
    speed_scale: Float[Array, ""]
    speed_bias: Float[Array, ""]

    def __init__(
        self,
        noise: NoiseParams,
        wheelbase: ArrayLike | None = None,
        steering_bias: ArrayLike = 0.0,
        range_bias: ArrayLike = 0.0,
        speed_scale: ArrayLike = 1.0,
        speed_bias: ArrayLike = 0.0,
    ):
        """**Arguments:** as the attributes (biases default to 0; `wheelbase` to ``None``:
        keep the filter's own)."""
        self.noise = noise
        self.wheelbase = None if wheelbase is None else jnp.asarray(wheelbase, dtype=float)
        self.steering_bias = jnp.asarray(steering_bias, dtype=float)
        self.range_bias = jnp.asarray(range_bias, dtype=float)
        self.speed_scale = jnp.asarray(speed_scale, dtype=float)
        self.speed_bias = jnp.asarray(speed_bias, dtype=float)

    @classmethod
    def from_filter(
        cls,
        filt: EKFSLAM,
        noise: NoiseParams,
        *,
        steering_bias: ArrayLike = 0.0,
        range_bias: ArrayLike = 0.0,
    ) -> ModelParams:
        """Parameters with the filter's own wheelbase (if its motion model has one)."""
        return cls(noise, getattr(filt.motion, "wheelbase", None), steering_bias, range_bias)

    def apply(self, filt: EKFSLAM) -> tuple[EKFSLAM, NoiseParams]:
        """The filter to run and its noise: `filt` with the wheelbase set and its models
        wrapped in `SpeedCalibration`, `SteeringBias` and `RangeBias` (always wrapped, so the
        structure, and hence the compiled code, does not depend on the values)."""
        motion = filt.motion
        if self.wheelbase is not None:
            if not hasattr(motion, "wheelbase"):
                raise ValueError(
                    f"ModelParams: {type(motion).__name__} has no wheelbase; use wheelbase=None"
                )
            motion = eqx.tree_at(lambda m: m.wheelbase, motion, self.wheelbase)
        motion = SteeringBias(
            SpeedCalibration(motion, self.speed_scale, self.speed_bias), self.steering_bias
        )
        sensor = RangeBias(filt.sensor, self.range_bias)
        return eqx.tree_at(lambda f: (f.motion, f.sensor), filt, (motion, sensor)), self.noise

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable values in natural units (standard deviations, not logs)."""
        d = {
            "control_std": np.asarray(self.noise.control_std).tolist(),
            "obs_std": np.asarray(self.noise.obs_std).tolist(),
            "steering_bias": float(self.steering_bias),
            "range_bias": float(self.range_bias),
            "speed_scale": float(self.speed_scale),
            "speed_bias": float(self.speed_bias),
        }
        if self.wheelbase is not None:
            d["wheelbase"] = float(self.wheelbase)
        return d


def tune_spec(
    params: ModelParams,
    *,
    control_noise: bool = True,
    obs_noise: bool = True,
    wheelbase: bool = False,
    steering_bias: bool = False,
    range_bias: bool = False,
    speed_scale: bool = False,
    speed_bias: bool = False,
) -> ModelParams:
    """A boolean filter spec over `params` (``True``: tuned), for `fit`'s `tune` argument.

    The default tunes the four noise sigmas and holds the model parameters fixed.
    """
    if wheelbase and params.wheelbase is None:
        raise ValueError("tune_spec: these parameters have no wheelbase to tune")
    spec = jax.tree.map(lambda _: False, params)
    spec = eqx.tree_at(
        lambda p: (
            p.noise.log_control_std,
            p.noise.log_obs_std,
            p.steering_bias,
            p.range_bias,
            p.speed_scale,
            p.speed_bias,
        ),
        spec,
        tuple(
            bool(x)
            for x in (control_noise, obs_noise, steering_bias, range_bias, speed_scale, speed_bias)
        ),
    )
    if params.wheelbase is not None:
        spec = eqx.tree_at(lambda p: p.wheelbase, spec, bool(wheelbase))
    return spec


def _resolve_spec(params: ModelParams, tune) -> PyTree[bool]:
    if tune is None:
        return tune_spec(params)
    if callable(tune) and not isinstance(tune, eqx.Module):  # a `where` as for eqx.tree_at
        false = jax.tree.map(lambda _: False, params)
        return eqx.tree_at(tune, false, replace_fn=lambda node: jax.tree.map(lambda _: True, node))
    return tune
