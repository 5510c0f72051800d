"""The ACFR utility vehicle (Victoria Park) and white control noise for irregular steps."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import wrap_if_needed
from ._base import AbstractMotionModel, register_motion_model


@register_motion_model(
    "acfr_ute",
    controls=("v", "steer"),
    params={"L": 2.83, "H": 0.76, "a": 0.95, "b": 0.5},  # the Victoria Park ute
    positive=("L",),
)
class AcfrUte(AbstractMotionModel):
    """The ACFR ute of the Victoria Park data set (Guivant & Nebot 2001), control
    ``(v_e, alpha)``: the speed measured by the encoder on the rear-left wheel and the front
    steering angle.

    The tracked point ``(x, y)`` is the **laser**, ``phi`` the vehicle heading. The rear-axle
    centre moves at ``v_c = v_e / (1 - (H/L) tan alpha)`` (the encoder sits ``H`` to the left of
    the centreline) and turns at ``omega = v_c tan(alpha) / L``; the laser, ``a + L`` ahead of the
    rear axle and ``b`` to the left of the centreline, moves as

    ``x += dt [v_c cos phi - omega ((a + L) sin phi + b cos phi)]``,
    ``y += dt [v_c sin phi + omega ((a + L) cos phi - b sin phi)]``, ``phi += dt omega``.

    A step with ``dt = 0`` leaves the pose exactly unchanged and has ``F_x = I``, ``F_u = 0``.
    """

    L: Float[Array, ""]
    H: Float[Array, ""]
    a: Float[Array, ""]
    b: Float[Array, ""]
    control_dim: ClassVar[int] = 2
    rigid: ClassVar[bool] = True

    def __init__(
        self, L: ArrayLike = 2.83, H: ArrayLike = 0.76, a: ArrayLike = 0.95, b: ArrayLike = 0.5
    ):
        """**Arguments** (metres; defaults: the Victoria Park ute, from ACFR's ``info.txt``):

        - `L`: wheelbase, front to rear axle (> 0).
        - `H`: lateral offset of the rear-left wheel encoder from the centreline.
        - `a`: how far the laser sits ahead of the front axle.
        - `b`: how far the laser sits to the left of the centreline.
        """
        self.L = jnp.asarray(L, dtype=float)
        self.H = jnp.asarray(H, dtype=float)
        self.a = jnp.asarray(a, dtype=float)
        self.b = jnp.asarray(b, dtype=float)

    def _rates(self, pose, control):
        v_e, alpha = control[0], control[1]
        tan = jnp.tan(alpha)
        denom = 1.0 - (self.H / self.L) * tan
        v_c = v_e / denom
        omega = v_c * tan / self.L
        ap = self.a + self.L
        s, c = jnp.sin(pose[2]), jnp.cos(pose[2])
        xdot = v_c * c - omega * (ap * s + self.b * c)
        ydot = v_c * s + omega * (ap * c - self.b * s)
        return xdot, ydot, omega, (v_e, tan, denom, v_c, ap, s, c)

    def __call__(self, pose, control, dt):
        xdot, ydot, omega, _ = self._rates(pose, control)
        return jnp.stack(
            [pose[0] + dt * xdot, pose[1] + dt * ydot, wrap_if_needed(pose[2] + dt * omega)]
        )

    def jacobians(self, pose, control, dt):
        xdot, ydot, omega, (v_e, tan, denom, v_c, ap, s, c) = self._rates(pose, control)
        zero, one = jnp.zeros_like(s), jnp.ones_like(s)
        dt = dt * one
        Fx = jnp.stack(
            [
                jnp.stack([one, zero, -dt * ydot]),
                jnp.stack([zero, one, dt * xdot]),
                jnp.stack([zero, zero, one]),
            ]
        )
        # d/dv_e
        dvc_dv = 1.0 / denom
        dw_dv = tan / (self.L * denom)
        # d/dalpha (sec^2 = 1 + tan^2)
        sec2 = 1.0 + tan * tan
        dvc_da = v_c * (self.H / self.L) * sec2 / denom
        dw_da = (dvc_da * tan + v_c * sec2) / self.L

        def col(dvc, dw):
            return jnp.stack(
                [
                    dt * (dvc * c - dw * (ap * s + self.b * c)),
                    dt * (dvc * s + dw * (ap * c - self.b * s)),
                    dt * dw,
                ]
            )

        Fu = jnp.stack([col(dvc_dv, dw_dv), col(dvc_da, dw_da)], axis=1)
        return Fx, Fu


class WhiteControlNoise(AbstractMotionModel):
    """Wrap a motion model so that its control noise is *white* in continuous time.

    The filter's control noise ``Q`` (`NoiseParams.Q`) is read as the covariance of a control
    held for `nominal_dt` seconds. A step of length ``dt`` then sees the averaged noise
    ``Q nominal_dt / dt``, so its contribution ``F_u Q F_u^T nominal_dt / dt`` grows linearly
    with ``dt`` (``F_u`` is proportional to ``dt``) and the covariance after an interval does not
    depend on how it is split into steps (e.g. by scans arriving between control samples).

    Implemented without touching the filters: `jacobians` returns ``F_u sqrt(nominal_dt / dt)``
    (``0`` for ``dt = 0``, guarded with a double ``where`` so gradients stay finite), which is what
    `EKFSLAM.predict` and FastSLAM 2.0's proposal use. The pose propagation is the wrapped
    model's. A filter that samples control noise directly from ``Q`` (FastSLAM 1.0) does not go
    through `jacobians`; scale its samples with `noise_scale`.
    """

    model: AbstractMotionModel
    nominal_dt: float = eqx.field(static=True)

    def __init__(self, model: AbstractMotionModel, nominal_dt: float):
        """**Arguments:**

        - `model`: the motion model to wrap.
        - `nominal_dt`: the control period (s) for which the control sigmas are given (> 0).
        """
        if not nominal_dt > 0:
            raise ValueError(f"WhiteControlNoise: nominal_dt must be > 0, got {nominal_dt}")
        self.model = model
        self.nominal_dt = float(nominal_dt)

    @property
    def control_dim(self) -> int:  # type: ignore[override]
        return self.model.control_dim

    @property
    def rigid(self) -> bool:  # type: ignore[override]
        return self.model.rigid  # F_u is rescaled, F_x and the poses are the model's

    def noise_scale(self, dt: Float[Array, ""]) -> Float[Array, ""]:
        """``sqrt(nominal_dt / dt)``, the factor on the control sigmas for a step of ``dt``
        (``0`` for ``dt <= 0``)."""
        dt = jnp.asarray(dt)
        pos = dt > 0
        safe = jnp.where(pos, dt, 1.0)
        return jnp.where(pos, jnp.sqrt(self.nominal_dt / safe), 0.0)

    def __call__(self, pose, control, dt):
        return self.model(pose, control, dt)

    def jacobians(self, pose, control, dt):
        Fx, Fu = self.model.jacobians(pose, control, dt)
        return Fx, Fu * self.noise_scale(dt).astype(Fu.dtype)
