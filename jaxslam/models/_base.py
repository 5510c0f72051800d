"""Abstract motion and observation models, and the registry of the motion models a log names."""

from __future__ import annotations

import abc
import dataclasses
import types
from collections.abc import Callable, Mapping, Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._misc import wrap_if_needed


class AbstractMotionModel(eqx.Module):
    """A vehicle motion model ``pose_k = f(pose_{k-1}, control_k, dt)``.

    Concrete models implement ``__call__``; they may override ``jacobians`` with a closed form
    (which the test suite checks against ``jax.jacfwd``).

    A model that moves the vehicle rigidly in its own frame (every planar vehicle model: see
    `transition_jacobian`), i.e. ``f(x, u, dt) = x (+) f(0, u, dt)``, sets ``rigid = True``:
    its ``F_x`` is then ``rigid_jacobian(pose, next_pose)``, a chain of its steps is a
    composition of increments (`trajectory`), and `jaxslam.EKFSLAM` composes a whole epoch's
    steps in closed form instead of one step at a time (the same numbers up to rounding, with
    far fewer kernels). The default, ``False``, is always correct.
    """

    control_dim: eqx.AbstractClassVar[int]
    rigid: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(
        self, pose: Float[Array, 3], control: Float[Array, " c"], dt: Float[Array, ""]
    ) -> Float[Array, 3]:
        """Propagate one step.

        **Arguments:**

        - `pose`: the pose ``(x, y, heading)`` before the step.
        - `control`: the control applied over the step.
        - `dt`: the step length in seconds.

        **Returns:** the pose after the step, heading wrapped to [-pi, pi).
        """

    def jacobians(
        self, pose: Float[Array, 3], control: Float[Array, " c"], dt: Float[Array, ""]
    ) -> tuple[Float[Array, "3 3"], Float[Array, "3 c"]]:
        """Jacobians ``(F_x, F_u)`` of the step w.r.t. pose and control (autodiff by default)."""
        return jax.jacfwd(self.__call__, argnums=(0, 1))(pose, control, dt)

    def trajectory(
        self, pose: Float[Array, 3], controls: Float[Array, "S c"], dt: Float[Array, " S"]
    ) -> Float[Array, "S 3"]:
        """The poses after each of ``S`` steps from `pose` (in its dtype), headings wrapped to
        [-pi, pi).

        A rigid model's step is an increment in the vehicle's own frame,
        ``f(x, u, dt) = x (+) f(0, u, dt)`` (``(+)``: composition in SE(2)), so the chain is
        written in closed form: the headings are the start heading plus cumulative sums of the
        increments' rotations, the positions the start plus cumulative sums of the increments
        rotated into the world frame (`compose_increments`; the same numbers up to rounding,
        no sequential loop). Other models: one step after the other (`step_trajectory`).
        """
        if not self.rigid:
            return step_trajectory(self, pose, controls, dt)
        deltas = jax.vmap(self, (None, 0, 0))(jnp.zeros_like(pose), controls, dt)
        return compose_increments(pose, deltas).astype(pose.dtype)

    def transition_jacobian(
        self, pose: Float[Array, 3], next_pose: Float[Array, 3]
    ) -> Float[Array, "3 3"]:
        """``F_x`` written in terms of the two poses a step connects.

        A planar vehicle model moves the vehicle rigidly in its own frame (``f(T x) = T f(x)``
        for every rigid motion ``T`` of the plane), so ``F_x = [[I, J (p' - p)], [0, 1]]`` with
        ``J`` the 90-degree rotation: at ``next_pose = f(pose, u, dt)`` this *is*
        `jacobians` ``[0]`` (the test suite checks it for every shipped model). FEJ and ideal
        EKFs evaluate it at other pairs of poses (first estimates, the truth), which keeps the
        linearised system's unobservable heading direction (Huang, Mourikis & Roumeliotis 2008).
        A model that is not rigid-body equivariant must override this.
        """
        return rigid_jacobian(pose, next_pose)


def step_trajectory(
    model: AbstractMotionModel,
    pose: Float[Array, 3],
    controls: Float[Array, "S c"],
    dt: Float[Array, " S"],
) -> Float[Array, "S 3"]:
    """`AbstractMotionModel.trajectory` one step after the other (a scan of the model, each
    pose in `pose`'s dtype): the definition, for any model."""

    def step(x, inp):
        x = model(x, *inp).astype(pose.dtype)
        return x, x

    return jax.lax.scan(step, pose, (controls, dt))[1]


def compose_increments(pose: Float[Array, 3], deltas: Float[Array, "S 3"]) -> Float[Array, "S 3"]:
    """The poses ``x_1..x_S`` of the chain ``x_{s+1} = x_s (+) deltas_s`` from ``x_0 = pose``,
    each ``delta = (dx, dy, dphi)`` in the frame of the pose it starts from: headings
    ``phi_s = phi_0 + sum_{t<s} dphi_t``, positions ``p_s = p_0 + sum_{t<s} R(phi_t) (dx, dy)_t``,
    all steps at once (cumulative sums: no loop). Headings are wrapped to [-pi, pi), and one
    already inside is kept bit for bit (a zero increment is exact)."""
    turned = jnp.cumsum(deltas[:, 2])  # heading change after each step
    start = pose[2] + jnp.concatenate([jnp.zeros_like(turned[:1]), turned[:-1]])  # ... before
    c, s = jnp.cos(start), jnp.sin(start)
    dx, dy = deltas[:, 0], deltas[:, 1]
    moved = jnp.cumsum(jnp.stack([c * dx - s * dy, s * dx + c * dy], axis=-1), axis=0)
    heading = wrap_if_needed(pose[2] + turned)
    return jnp.concatenate([pose[:2] + moved, heading[:, None]], axis=1)


def rigid_jacobian(pose: Float[Array, 3], point: Float[Array, " 2+"]) -> Float[Array, "3 3"]:
    """``[[1, 0, -(b_y - a_y)], [0, 1, b_x - a_x], [0, 0, 1]]`` for ``a = pose``, ``b = point``:
    the Jacobian w.r.t. ``pose`` of a point carried rigidly with the vehicle, expressed through
    where the point is (rows 0-1), plus the heading row."""
    d = point[:2] - pose[:2]
    zero, one = jnp.zeros_like(d[0]), jnp.ones_like(d[0])
    return jnp.stack(
        [
            jnp.stack([one, zero, -d[1]]),
            jnp.stack([zero, one, d[0]]),
            jnp.stack([zero, zero, one]),
        ]
    )


class AbstractObservationModel(eqx.Module):
    """A landmark observation model ``z = h(pose, landmark)`` with its inverse."""

    obs_dim: eqx.AbstractClassVar[int]

    @abc.abstractmethod
    def __call__(self, pose: Float[Array, 3], landmark: Float[Array, 2]) -> Float[Array, " o"]:
        """Predicted observation of ``landmark`` from ``pose``."""

    @abc.abstractmethod
    def residual(self, z: Float[Array, " o"], z_pred: Float[Array, " o"]) -> Float[Array, " o"]:
        """Innovation ``z - z_pred`` with angular components wrapped."""

    @abc.abstractmethod
    def inverse(self, pose: Float[Array, 3], z: Float[Array, " o"]) -> Float[Array, 2]:
        """Landmark position implied by observation ``z`` taken from ``pose``."""

    @abc.abstractmethod
    def visible(self, pose: Float[Array, 3], landmarks: Float[Array, "n 2"]) -> Array:
        """Boolean mask of the landmarks the sensor can see from ``pose``."""

    def is_valid(self, z: Float[Array, "*M o"]) -> Array:
        """Whether each observation is well formed (default: finite)."""
        return jnp.all(jnp.isfinite(z), axis=-1)

    def footprint(self) -> float | None:
        """The volume of the measurement space the sensor's observations fill (a range-bearing
        sensor: ``max_range * 2 half_fov``, in m rad). An observation that no mapped landmark
        explains (a new landmark, or clutter) has the uniform density ``1 / footprint`` in
        the likelihood of all observations (`jaxslam.filters.AbstractAssociation.scan_loglik`).
        Default ``None``: no natural footprint; the association's `clutter_density` then says
        the density (tuning a gated association needs one or the other)."""
        return None

    def could_match(
        self,
        pose: Float[Array, 3],
        pose_cov: Float[Array, "3 3"],
        landmarks: Float[Array, "N 2"],
        landmark_covs: Float[Array, "N 2 2"],
        z: Float[Array, "M o"],
        R: Float[Array, "o o"],
        gate: float,
    ) -> Bool[Array, "M N"]:
        """A coarse spatial test before the Mahalanobis one: false only where observation
        ``z[m]`` certainly has an NIS above `gate` against landmark ``n``, with the innovation
        covariance ``S = H_f C_n H_f^T + R + H_v P H_v^T`` (`pose_cov` ``P``; zero where the
        pose is known). A filter computes the NIS only for the pairs that pass (FastSLAM's
        ``candidates``). Default: every pair passes (no geometry to exploit)."""
        return jnp.ones((z.shape[0], landmarks.shape[0]), bool)

    def jacobians(
        self, pose: Float[Array, 3], landmark: Float[Array, 2]
    ) -> tuple[Float[Array, "o 3"], Float[Array, "o 2"]]:
        """Jacobians ``(H_v, H_f)`` w.r.t. the pose and the landmark (autodiff by default)."""
        return jax.jacfwd(self.__call__, argnums=(0, 1))(pose, landmark)

    def inverse_jacobians(
        self, pose: Float[Array, 3], z: Float[Array, " o"]
    ) -> tuple[Float[Array, "2 3"], Float[Array, "2 o"]]:
        """Jacobians ``(G_v, G_z)`` of the inverse observation."""
        return jax.jacfwd(self.inverse, argnums=(0, 1))(pose, z)


# -- the motion models a log.json can name ------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LoggedMotionModel:
    """How a motion model appears in a log (`jaxslam.data.LogConfig`): its ``motion.model``
    name, the control columns of ``controls.csv``, its ``motion.*`` parameters with their
    defaults (None: required) and those that must be > 0, and how it is built from them."""

    name: str
    model: type[AbstractMotionModel]
    controls: tuple[str, ...]
    params: Mapping[str, float | None]
    positive: frozenset[str]
    build: Callable[..., AbstractMotionModel]

    def from_params(self, params: Mapping[str, float]) -> AbstractMotionModel:
        """The model with the (validated) parameters of a log, passed as keywords."""
        return self.build(**params)


_MOTION_MODELS: dict[str, LoggedMotionModel] = {}


def register_motion_model(
    name: str,
    *,
    controls: Sequence[str],
    params: Mapping[str, float | None] | None = None,
    positive: Sequence[str] = (),
    build: Callable[..., AbstractMotionModel] | None = None,
):
    """A class decorator that makes a motion model readable from a log by `name`.

    **Arguments:**

    - `name`: the ``motion.model`` value of ``log.json``.
    - `controls`: the names of its control columns in ``controls.csv`` (one per control).
    - `params`: its ``motion.*`` parameters, each with its default (None: required); the
      defaults also fill in a parameter the file leaves out.
    - `positive`: the parameters that must be > 0.
    - `build`: called with the parameters as keywords (default: the class itself).

    Registration order is the order `motion_model_registry` lists the models in (and error
    messages name them in)."""
    params = dict(params or {})
    positive = frozenset(positive)

    def register(cls):
        if not (isinstance(cls, type) and issubclass(cls, AbstractMotionModel)):
            raise TypeError(f"register_motion_model: {cls!r} is not an AbstractMotionModel")
        if not isinstance(name, str) or not name:
            raise ValueError(
                f"register_motion_model: name must be a non-empty string, got {name!r}"
            )
        dim = getattr(cls, "control_dim", None)
        if isinstance(dim, int) and dim != len(controls):
            raise ValueError(
                f"register_motion_model: {cls.__qualname__} takes {dim} controls, "
                f"{len(controls)} control columns given: {list(controls)}"
            )
        if name in _MOTION_MODELS:
            raise ValueError(
                f"register_motion_model: {name!r} is already the log name of "
                f"{_MOTION_MODELS[name].model.__qualname__}"
            )
        if not positive <= set(params):
            raise ValueError(
                f"register_motion_model: positive parameters {sorted(positive - set(params))} "
                f"of {name!r} are not among its parameters {sorted(params)}"
            )
        _MOTION_MODELS[name] = LoggedMotionModel(
            name=name,
            model=cls,
            controls=tuple(controls),
            params=types.MappingProxyType(params),
            positive=positive,
            build=cls if build is None else build,
        )
        return cls

    return register


def unregister_motion_model(name: str) -> LoggedMotionModel:
    """Remove the log name `name` (e.g. a model a test registered); returns its entry."""
    return _MOTION_MODELS.pop(name)


def motion_model_registry() -> Mapping[str, LoggedMotionModel]:
    """The motion models a log can name, by name, in registration order (a read-only view)."""
    return types.MappingProxyType(_MOTION_MODELS)
