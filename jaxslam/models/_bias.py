"""Models with a constant bias: wrappers around a motion or observation model (the wrapped
model is not changed), so a bias can be fitted (`jaxslam.tuning.ModelParams`)."""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._base import AbstractMotionModel, AbstractObservationModel


class SteeringBias(AbstractMotionModel):
    """A two-control motion model (e.g. `jaxslam.Bicycle`) whose second control (the steering
    angle) is measured with a constant offset: the model is ``f(pose, (V, G - bias), dt)``.

    The data convention is ``G_measured = G_true + bias + noise``; `bias` in radians.
    """

    model: AbstractMotionModel
    bias: Float[Array, ""]
    control_dim: ClassVar[int] = 2

    def __init__(self, model: AbstractMotionModel, bias: ArrayLike = 0.0):
        """**Arguments:**

        - `model`: the wrapped motion model (two controls, the second one steering).
        - `bias`: the steering offset in radians.
        """
        if model.control_dim != 2:
            raise ValueError(
                f"SteeringBias: the model must take 2 controls, {type(model).__name__} takes "
                f"{model.control_dim}"
            )
        self.model = model
        self.bias = jnp.asarray(bias, dtype=float)

    @property
    def rigid(self) -> bool:  # type: ignore[override]
        return self.model.rigid  # a shifted control moves the vehicle as the model does

    def _correct(self, control):
        return control.at[1].add(-self.bias.astype(control.dtype))

    def __call__(self, pose, control, dt):
        return self.model(pose, self._correct(control), dt)

    def jacobians(self, pose, control, dt):
        return self.model.jacobians(pose, self._correct(control), dt)


class SpeedCalibration(AbstractMotionModel):
    """A two-control motion model whose first control (the speed) is measured with a scale
    error and an offset: the model is ``f(pose, ((v - bias) / scale, c_2), dt)``.

    The data convention is ``v_measured = scale v_true + bias + noise`` (odometry: a wrong
    wheel radius is a scale, an encoder offset a bias); `bias` in the speed's units. The
    control noise stays on the measured speed, so its Jacobian carries ``1 / scale``.
    """

    model: AbstractMotionModel
    scale: Float[Array, ""]
    bias: Float[Array, ""]
    control_dim: ClassVar[int] = 2

    def __init__(self, model: AbstractMotionModel, scale: ArrayLike = 1.0, bias: ArrayLike = 0.0):
        """**Arguments:**

        - `model`: the wrapped motion model (two controls, the first one the speed).
        - `scale`: the speed's scale factor (1: none).
        - `bias`: the speed offset (0: none).
        """
        if model.control_dim != 2:
            raise ValueError(
                f"SpeedCalibration: the model must take 2 controls, {type(model).__name__} "
                f"takes {model.control_dim}"
            )
        self.model = model
        self.scale = jnp.asarray(scale, dtype=float)
        self.bias = jnp.asarray(bias, dtype=float)

    @property
    def rigid(self) -> bool:  # type: ignore[override]
        return self.model.rigid  # a rescaled speed moves the vehicle as the model does

    def _correct(self, control):
        s, b = self.scale.astype(control.dtype), self.bias.astype(control.dtype)
        return control.at[0].set((control[0] - b) / s)

    def __call__(self, pose, control, dt):
        return self.model(pose, self._correct(control), dt)

    def jacobians(self, pose, control, dt):
        Fx, Fu = self.model.jacobians(pose, self._correct(control), dt)
        return Fx, Fu.at[:, 0].divide(self.scale.astype(Fu.dtype))


class RangeBias(AbstractObservationModel):
    """A range-bearing sensor whose ranges carry a constant offset: ``h = h_0 + (bias, 0)``.

    The data convention is ``r_measured = r_true + bias + noise``; `bias` in metres.
    """

    sensor: AbstractObservationModel
    bias: Float[Array, ""]
    obs_dim: ClassVar[int] = 2

    def __init__(self, sensor: AbstractObservationModel, bias: ArrayLike = 0.0):
        """**Arguments:**

        - `sensor`: the wrapped observation model (range first, e.g. `jaxslam.RangeBearing`).
        - `bias`: the range offset in metres.
        """
        self.sensor = sensor
        self.bias = jnp.asarray(bias, dtype=float)

    def _shift(self, z, sign):
        return z.at[..., 0].add(sign * self.bias.astype(z.dtype))

    def __call__(self, pose, landmark):
        return self._shift(self.sensor(pose, landmark), 1.0)

    def residual(self, z, z_pred):
        return self.sensor.residual(z, z_pred)

    def inverse(self, pose, z):
        return self.sensor.inverse(pose, self._shift(z, -1.0))

    def inverse_jacobians(self, pose, z):
        return self.sensor.inverse_jacobians(pose, self._shift(z, -1.0))

    def jacobians(self, pose, landmark):
        return self.sensor.jacobians(pose, landmark)

    def visible(self, pose, landmarks):
        return self.sensor.visible(pose, landmarks)

    def is_valid(self, z):
        return self.sensor.is_valid(z)

    def footprint(self):
        return self.sensor.footprint()
