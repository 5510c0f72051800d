"""Where an EKF evaluates its Jacobians: one small final class per choice.

Predicted observations and innovations always use the current estimate; a linearisation only
says at which points the motion, observation and initialisation Jacobians are taken:

- `Standard`: at the current estimate (the EKF and the iterated EKF);
- `FEJ`: first-estimates Jacobians (Huang, Mourikis & Roumeliotis 2008): the vehicle
  transition between the pose's first estimates ``x_{k|k-1} -> x_{k+1|k}``, observation and
  initialisation Jacobians at the predicted pose and each landmark's first estimate, so the
  linearised system keeps the three unobservable directions (x, y, heading);
- `Ideal`: at the true state (`IdealTruth`, simulation only): the oracle the others are judged
  against.

`EKFSLAM(linearization=...)` takes one of these (or its name: ``"standard"``, ``"fej"``,
``"ideal"``). A linearisation that keeps points of its own carries them in `EKFState.lin`
(`Linearization`); a new one is one more subclass of `AbstractLinearization` here.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..models import AbstractMotionModel


class Linearization(eqx.Module):
    """Where the FEJ and ideal EKFs evaluate their Jacobians (carried in `EKFState.lin`).

    - `pose`: the vehicle's first estimate of its current pose, ``x_{k|k-1}`` (the pose as
      predicted, before the update that followed);
    - `landmarks` ``(N, 2)``: each landmark's first estimate (its position when it was added);
    - `step`: the number of control steps so far (the index into `IdealTruth.poses`).
    """

    pose: Float[Array, " 3"]
    landmarks: Float[Array, "N 2"]
    step: Int[Array, ""]


class IdealTruth(eqx.Module):
    """The true state for the ideal EKF (simulation only): `poses` ``(T, 3)``, the true pose
    before each control step and after the last (index 0 is the start, so a run of ``K`` epochs
    of ``S`` steps needs ``T >= K S + 1``), and `landmarks` ``(L, 2)``, the true landmark
    positions indexed by true id (a slot's id is `EKFState.slot_id`)."""

    poses: Float[Array, "T 3"]
    landmarks: Float[Array, "L 2"]

    def __init__(self, poses, landmarks):
        poses = jnp.asarray(poses, dtype=float)
        landmarks = jnp.asarray(landmarks, dtype=float)
        if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 1:
            raise ValueError(f"IdealTruth: poses must have shape (T, 3), got {poses.shape}")
        if landmarks.ndim != 2 or landmarks.shape[1] != 2:
            raise ValueError(f"IdealTruth: landmarks must have shape (L, 2), got {landmarks.shape}")
        self.poses = poses
        self.landmarks = landmarks

    @classmethod
    def from_scenario(cls, scenario) -> IdealTruth:
        """The true course and map of a simulated `jaxslam.Scenario`."""
        return cls(scenario.course_poses, scenario.landmarks)

    def landmarks_of(self, ids: Int[Array, " k"], fallback: Float[Array, "k 2"]) -> Array:
        """The true positions of landmarks `ids`; `fallback` where an id is unknown (< 0) or
        not in the truth."""
        L = self.landmarks.shape[0]
        known = (ids >= 0) & (ids < L)
        return jnp.where(known[:, None], self.landmarks[jnp.clip(ids, 0, L - 1)], fallback)


class AbstractLinearization(eqx.Module):
    """Where `EKFSLAM` takes its Jacobians. The filter calls these at its four linearisation
    sites: the start (`init_points`), the prediction (`epoch_points` for a rigid motion model's
    closed form, `step_jacobians` for the step-by-step recursion), the update
    (`observation_points`) and the augmentation (`landmark_points`)."""

    name: ClassVar[str]
    fixed: ClassVar[bool]  # the points do not move with the estimate (no iterated update)

    def init_points(self, pose: Float[Array, " 3"], capacity: int) -> Linearization | None:
        """The points carried in `EKFState.lin` at the start; ``None``: none carried."""
        return Linearization(
            pose=pose, landmarks=jnp.zeros((capacity, 2), pose.dtype), step=jnp.zeros((), jnp.int32)
        )

    @abc.abstractmethod
    def epoch_points(self, lin, x0, after):
        """For a rigid motion model's epoch of ``S`` steps from `x0` through `after` ``(S, 3)``
        (the predicted poses): ``(at (S, 3), first (3,), later (S, 3))``: where each step's
        ``F_u`` is taken, and the poses the composed transition runs from and through."""

    @abc.abstractmethod
    def step_jacobians(self, motion: AbstractMotionModel, x, x_next, u, dt, anchor, k):
        """``(F_x, F_u)`` of the step ``k`` from `x` to `x_next` (the estimates) with control
        `u`; `anchor` is the first estimate of `x` (the previous step's `x_next`)."""

    def observation_points(self, state, capacity: int):
        """Where the observation Jacobians of every slot are taken: ``None`` (the current
        estimate) or ``(pose (3,), landmarks (N, 2))``."""
        return None

    def landmark_points(self, ids, estimates):
        """The positions the initialisation Jacobian of new landmarks (ids `ids`, initialised
        at `estimates` ``(M, 2)``) is taken between, with the pose's point."""
        return estimates

    def check_data(self, data) -> None:
        """Eager checks of a run's measurements (see `AbstractFilter.check_data`)."""


class Standard(AbstractLinearization):
    """Every Jacobian at the current estimate: the EKF (and, with ``iterations > 1``, the
    iterated EKF)."""

    name: ClassVar[str] = "standard"
    fixed: ClassVar[bool] = False

    def init_points(self, pose, capacity):
        return None

    def epoch_points(self, lin, x0, after):
        return jnp.concatenate([x0[None], after[:-1]]), x0, after

    def step_jacobians(self, motion, x, x_next, u, dt, anchor, k):
        return motion.jacobians(x, u, dt)


class FEJ(AbstractLinearization):
    """First-estimates Jacobians (Huang, Mourikis & Roumeliotis 2008): the transition between
    the pose's first estimates, the observation and initialisation Jacobians at the predicted
    pose and each landmark's first estimate (carried in `EKFState.lin`)."""

    name: ClassVar[str] = "fej"
    fixed: ClassVar[bool] = True

    def epoch_points(self, lin, x0, after):
        return jnp.concatenate([x0[None], after[:-1]]), lin.pose, after

    def step_jacobians(self, motion, x, x_next, u, dt, anchor, k):
        _, Fu = motion.jacobians(x, u, dt)
        return motion.transition_jacobian(anchor, x_next), Fu

    def observation_points(self, state, capacity):
        return state.lin.pose, state.lin.landmarks


class Ideal(AbstractLinearization):
    """Every Jacobian at the true state (simulation only): the true poses each step connects,
    the true pose and landmark for the observation and initialisation Jacobians (a slot whose
    landmark has no true id falls back to its estimate)."""

    truth: IdealTruth
    name: ClassVar[str] = "ideal"
    fixed: ClassVar[bool] = True

    def __init__(self, truth: IdealTruth):
        if not isinstance(truth, IdealTruth):
            raise TypeError(f"Ideal: truth must be an IdealTruth, got {type(truth).__name__}")
        self.truth = truth

    def epoch_points(self, lin, x0, after):
        S = after.shape[0]
        a = jax.lax.dynamic_slice_in_dim(self.truth.poses, lin.step, S + 1)
        return a[:-1], a[0], a[1:]

    def step_jacobians(self, motion, x, x_next, u, dt, anchor, k):
        x_true = self.truth.poses[k]
        _, Fu = motion.jacobians(x_true, u, dt)
        return motion.transition_jacobian(x_true, self.truth.poses[k + 1]), Fu

    def observation_points(self, state, capacity):
        est = state.mean[3:].reshape(capacity, 2)
        return self.truth.poses[state.lin.step], self.truth.landmarks_of(state.slot_id, est)

    def landmark_points(self, ids, estimates):
        return self.truth.landmarks_of(ids, estimates)

    def check_data(self, data):
        K, S = data.dt.shape
        T = self.truth.poses.shape[0]
        if T < K * S + 1:
            raise ValueError(
                f"EKFSLAM(linearization='ideal'): the truth holds {T} poses but {K} epochs of "
                f"{S} steps need {K * S + 1} (one per control step plus the start)"
            )


LINEARIZATIONS = {"standard": Standard, "fej": FEJ, "ideal": Ideal}
"""The linearisations by name (`EKFSLAM`'s ``linearization`` option)."""
