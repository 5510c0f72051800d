"""Gradient-based tuning of EKF-SLAM noise and model parameters (SLAM_REFERENCE §6).

The EKF is differentiable end to end, so the parameters of a filter can be fitted to data by
gradient (Abbeel et al. 2005): maximise the innovation likelihood (no ground truth needed, so it
works on real logs), or minimise a supervised loss against ground truth (pose error, NEES
calibration). The pieces:

- `ModelParams`: everything tunable in one pytree: the `NoiseParams` (log standard
  deviations, unconstrained), the bicycle's wheelbase, a constant steering bias and a range
  bias. `ModelParams.apply` turns a base filter plus parameters into the filter to run, by
  *wrapping* its models in `SteeringBias` and `RangeBias` (the base models are not changed).
- Losses, plain differentiable functions of ``(filter, params, data)`` averaged over a batch of
  runs: `innovation_nll`, `pose_loss`, `nees_loss`, and `innovation_residuals` (whitened
  innovations, for least-squares solvers).
- `fit`: minimise a loss with an optimistix solver (BFGS by default, Levenberg-Marquardt on
  whitened innovations as an option) over a user-chosen subset of the parameters (an equinox
  filter spec), returning a `FitResult` with the loss history and the `optimistix.Solution`.
- `tune_job`: the ``jaxslam tune`` job: simulate, fit from a wrong start, write ``tune.json``
  and ``tune.png``.

**Gradients.** The losses run the filter with `run_filter(..., checkpoint_every=c)` (default
``c ~ sqrt(K)``, `default_checkpoint`), so reverse mode stores the filter state only at segment
boundaries plus one segment's residuals, not every epoch's covariance, and the EKF's
covariance kernels take their hand-written reverse rules (`EKFSLAM`, "Reverse mode"). Such a
run has no forward mode: `jax.jvp` / `jax.jacfwd` of a loss want ``checkpoint_every=None``
(the default of `innovation_residuals`, whose least-squares solvers differentiate forwards;
`fit` picks it for a forward-mode solver). With nearest-neighbour association
the association is decided on the forward pass and held fixed for the gradient (the gradient is
that of the filter with the associations it chose; it is exact wherever a small change of the
parameters does not flip a decision).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray, PyTree

from . import metrics
from ._xla import SIMULATOR_COMPILER_OPTIONS, filter_jit
from .filters import EKFSLAM, RUN_AXIS, AbstractFilter, SaveAt, run_filter
from .models import AbstractMotionModel, AbstractObservationModel, NoiseParams
from .sim import Measurements, Scenario, SimData, simulate

# Offset per observation row (one diagonal element of chol(S)) that keeps the log-determinant
# residual of `innovation_residuals` real: valid while every diagonal of chol(S) exceeds e^-30.
_LOGDET_OFFSET = 30.0

# -- models with biases (wrappers, not subclasses) ------------------------------------------------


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


# -- the tunable parameters -------------------------------------------------------------------


class ModelParams(eqx.Module):
    """Everything `fit` can tune, as one pytree.

    - `noise`: the `NoiseParams` (log standard deviations);
    - `wheelbase`: the bicycle's wheelbase in metres (``None`` for models without one);
    - `steering_bias`: the constant steering offset of the controls (radians, see
      `SteeringBias`);
    - `range_bias`: the constant range offset of the observations (metres, see `RangeBias`).

    Choose the tuned leaves with an equinox filter spec (see `fit`).
    """

    noise: NoiseParams
    wheelbase: Float[Array, ""] | None
    steering_bias: Float[Array, ""]
    range_bias: Float[Array, ""]

    def __init__(
        self,
        noise: NoiseParams,
        wheelbase: ArrayLike | None = None,
        steering_bias: ArrayLike = 0.0,
        range_bias: ArrayLike = 0.0,
    ):
        """**Arguments:** as the attributes (biases default to 0; `wheelbase` to ``None``:
        keep the filter's own)."""
        self.noise = noise
        self.wheelbase = None if wheelbase is None else jnp.asarray(wheelbase, dtype=float)
        self.steering_bias = jnp.asarray(steering_bias, dtype=float)
        self.range_bias = jnp.asarray(range_bias, dtype=float)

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
        wrapped in `SteeringBias` / `RangeBias` (always wrapped, so the structure, and hence
        the compiled code, does not depend on the values)."""
        motion = filt.motion
        if self.wheelbase is not None:
            if not hasattr(motion, "wheelbase"):
                raise ValueError(
                    f"ModelParams: {type(motion).__name__} has no wheelbase; use wheelbase=None"
                )
            motion = eqx.tree_at(lambda m: m.wheelbase, motion, self.wheelbase)
        motion = SteeringBias(motion, self.steering_bias)
        sensor = RangeBias(filt.sensor, self.range_bias)
        return eqx.tree_at(lambda f: (f.motion, f.sensor), filt, (motion, sensor)), self.noise

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable values in natural units (standard deviations, not logs)."""
        d = {
            "control_std": np.asarray(self.noise.control_std).tolist(),
            "obs_std": np.asarray(self.noise.obs_std).tolist(),
            "steering_bias": float(self.steering_bias),
            "range_bias": float(self.range_bias),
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
) -> ModelParams:
    """A boolean filter spec over `params` (``True``: tuned), for `fit`'s `tune` argument.

    The default tunes the four noise sigmas and holds the model parameters fixed.
    """
    if wheelbase and params.wheelbase is None:
        raise ValueError("tune_spec: these parameters have no wheelbase to tune")
    spec = jax.tree.map(lambda _: False, params)
    spec = eqx.tree_at(
        lambda p: (p.noise.log_control_std, p.noise.log_obs_std, p.steering_bias, p.range_bias),
        spec,
        (bool(control_noise), bool(obs_noise), bool(steering_bias), bool(range_bias)),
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


# -- losses -------------------------------------------------------------------------------------


def _batch(data):
    """``(Measurements, Truth | None)`` with a leading run axis (added for a single run)."""
    if isinstance(data, SimData):
        meas, truth = data.measurements, data.truth
    elif isinstance(data, Measurements):
        meas, truth = data, None
    else:
        raise TypeError(
            f"tuning: `data` must be a jaxslam.SimData or Measurements, got {type(data).__name__}"
        )
    if meas.controls.ndim == 3:  # one run
        meas = jax.tree.map(lambda a: a[None], meas)
        truth = None if truth is None else jax.tree.map(lambda a: a[None], truth)
    if meas.controls.ndim != 4:
        raise ValueError(
            f"tuning: controls must have shape (K, S, c) or (runs, K, S, c), got "
            f"{meas.controls.shape}"
        )
    return meas, truth


def default_checkpoint(num_epochs: int, levels: int = 1) -> int | tuple[int, ...]:
    """The rematerialisation segment for ``K`` epochs (`run_filter`'s `checkpoint_every`).

    ``levels=1``: about ``sqrt(K)``, which minimises the reverse pass's memory for one level
    (``K/c`` boundary states plus ``c`` epochs of residuals) at the price of one more forward
    pass. A divisor of ``K`` within a factor 2 of ``sqrt(K)`` is preferred (the one with the
    least ``K/c + c``): a remainder segment is a second copy of the scan body and roughly
    doubles the compile time. Otherwise ``ceil(sqrt(K))`` with a remainder.

    ``levels=L > 1``: nested segments ``(c_1, ..., c_L)``, ``c_i = s^(L + 1 - i)`` with
    ``s ~ K^(1/(L+1))`` (each a multiple of the next, so only the outermost level has a
    remainder), so that reverse mode stores ``~ L K^(1/(L+1))`` boundary states plus
    ``c_L ~ K^(1/(L+1))`` epochs of residuals, at the price of ``L`` forward passes more than
    none (each segment of a level is rerun to rebuild the boundaries of the next).
    """
    K = int(num_epochs)
    if int(levels) != levels or levels < 1:
        raise ValueError(f"default_checkpoint: levels must be a positive integer, got {levels!r}")
    levels = int(levels)
    if levels > 1:
        step = max(2, round(K ** (1 / (levels + 1))))
        return tuple(step ** (levels + 1 - i) for i in range(1, levels + 1))
    if K < 4:
        return max(K, 1)
    r = math.sqrt(K)
    divisors = [c for c in range(max(1, math.ceil(r / 2)), int(2 * r) + 1) if K % c == 0]
    if divisors:
        return min(divisors, key=lambda c: (K // c + c, c))
    return math.ceil(r)


def _resolve(filt, params):
    if isinstance(params, NoiseParams):
        return filt, params
    if isinstance(params, ModelParams):
        return params.apply(filt)
    raise TypeError(f"tuning: params must be ModelParams or NoiseParams, got {type(params)}")


def _traces(filt, params, data, *, pose, init_pose, init_cov, checkpoint_every, key=None):
    """The batch's traces; a filter that samples runs run ``r`` with
    ``jax.random.split(key, runs)[r]``."""
    filt, noise = _resolve(filt, params)
    meas, truth = _batch(data)
    R, K = meas.controls.shape[:2]
    ce = default_checkpoint(K) if checkpoint_every == "auto" else checkpoint_every
    saveat = SaveAt(pose=pose, info=True)
    keys = None if key is None else jr.split(key, R)

    def one(m, k):
        return run_filter(
            filt,
            noise,
            m,
            init_pose=init_pose,
            init_cov=init_cov,
            key=k,
            saveat=saveat,
            throw=False,
            checkpoint_every=ce,
        )

    return jax.vmap(one, axis_name=RUN_AXIS)(meas, keys), truth


def _need_truth(truth, name):
    if truth is None:
        raise ValueError(f"{name}: needs ground truth: pass a jaxslam.SimData, not Measurements")


# The reductions, shared by every public loss (so testing one path tests them all).


def _nll_term(tr):
    return -jnp.mean(jnp.sum(tr.info.loglik, axis=-1))


def _pose_term(tr, truth, heading_weight):
    e = metrics.pose_error(truth.pose, tr.pose)
    return jnp.mean(e[..., 0] ** 2 + e[..., 1] ** 2 + heading_weight * e[..., 2] ** 2)


def _log_anees_term(tr, truth):
    e = metrics.pose_error(truth.pose, tr.pose)
    anees = jnp.mean(metrics.nees(e, tr.pose_cov), axis=0)
    return jnp.log(anees) - math.log(3.0)


def innovation_nll(
    filt: EKFSLAM,
    params: ModelParams | NoiseParams,
    data: SimData | Measurements,
    *,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
) -> Float[Array, ""]:
    """The negative innovation log-likelihood ``-sum_k log N(nu_k; 0, S_k)`` of a run (the
    prediction-error decomposition of ``-log p(z_1:K | u_1:K, params)``, up to the EKF's
    linearisation), averaged over the runs of a batch. Needs no ground truth.

    The sum runs over the observations the filter updated with. With known association that
    is every observation of a mapped landmark, a set fixed by the data. With nearest-neighbour
    (or other gated) association it is the set that passed the gates, which depends on the
    parameters: each accepted observation adds roughly ``-log(2 pi) - log det(S)/2 > 0``, so
    the NLL then favours noise large enough to accept more observations and is not the
    likelihood of fixed data (on the reference map, a x3 start converged to process noise ~2.8x
    the truth). Tune nn filters on data with known association (simulation) or from a start near
    the truth.

    **Arguments:**

    - `filt`: the base filter (`EKFSLAM`).
    - `params`: `ModelParams` (or plain `NoiseParams`: the filter's own models).
    - `data`: `Measurements` or `SimData`, one run ``(K, ...)`` or a batch ``(runs, K, ...)``.
    - `init_pose`, `init_cov`: as for `run_filter` (default: zero pose, zero covariance).
    - `checkpoint_every`: the rematerialisation segment of `run_filter` (``"auto"``:
      `default_checkpoint`, about ``sqrt(K)``; a tuple: nested segments, less memory, e.g.
      ``default_checkpoint(K, levels=2)``; ``None``: none). It sets the run up for reverse
      mode (memory, time; the same values): with it there is no forward mode (``jax.jvp``,
      ``jax.jacfwd``), which needs ``None``.

    **Returns:** a scalar.
    """
    tr, _ = _traces(
        filt,
        params,
        data,
        pose=False,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
    )
    return _nll_term(tr)


def particle_nll(
    filt: AbstractFilter,
    params: ModelParams | NoiseParams,
    data: SimData | Measurements,
    *,
    key: PRNGKeyArray,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
) -> Float[Array, ""]:
    """The negative log of a particle filter's marginal-likelihood estimate
    ``-log p^(z_1:K)`` (`FastSLAM`: ``sum_k log sum_i W_i w_i``), averaged over the runs of a
    batch; run ``r`` uses ``jax.random.split(key, runs)[r]`` (common random numbers: a fixed
    `key` makes the loss a deterministic, differentiable function of the parameters).

    Its gradient is a particle estimate of the score: pathwise through the reparameterised
    proposal samples and, through resampling, the stop-gradient estimator of Scibior & Wood
    (2021) (or the soft-resampling gradient, as `FastSLAM`'s `resample_gradient` says). Use it
    with `fit` as ``loss=lambda f, p, d: particle_nll(f, p, d, key=key)``.

    Arguments as `innovation_nll`, plus `key`.
    """
    tr, _ = _traces(
        filt,
        params,
        data,
        pose=False,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
        key=key,
    )
    return _nll_term(tr)


def pose_loss(
    filt: EKFSLAM,
    params: ModelParams | NoiseParams,
    data: SimData,
    *,
    heading_weight: float = 1.0,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
) -> Float[Array, ""]:
    """Supervised: the mean squared pose error ``e_x^2 + e_y^2 + heading_weight e_phi^2``
    (m^2; `heading_weight` in m^2/rad^2) over the epochs and runs. Arguments as
    `innovation_nll`; `data` must be `SimData` (ground truth)."""
    tr, truth = _traces(
        filt,
        params,
        data,
        pose=True,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
    )
    _need_truth(truth, "pose_loss")
    return _pose_term(tr, truth, heading_weight)


def nees_loss(
    filt: EKFSLAM,
    params: ModelParams | NoiseParams,
    data: SimData,
    *,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
) -> Float[Array, ""]:
    """Supervised NEES calibration: ``mean_k (log ANEES_k - log 3)^2``, where ``ANEES_k`` is the
    pose NEES of epoch ``k`` averaged over the runs (3 dof: a consistent filter has
    ``ANEES_k ~ 3``). The log makes over- and under-confidence by the same factor cost the same.
    Use a batch of many runs (a single run's NEES is one chi-square sample per epoch).
    Arguments as `innovation_nll`; `data` must be `SimData` (ground truth)."""
    tr, truth = _traces(
        filt,
        params,
        data,
        pose=True,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
    )
    _need_truth(truth, "nees_loss")
    return jnp.mean(_log_anees_term(tr, truth) ** 2)


def loss_terms(
    filt: EKFSLAM,
    params: ModelParams | NoiseParams,
    data: SimData,
    *,
    heading_weight: float = 1.0,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
) -> dict[str, Float[Array, ""]]:
    """`innovation_nll`, `pose_loss` and `nees_loss` (keys ``"nll"``, ``"pose"``, ``"nees"``)
    from one filter pass over `data` (`SimData`). Arguments as those functions."""
    tr, truth = _traces(
        filt,
        params,
        data,
        pose=True,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
    )
    _need_truth(truth, "loss_terms")
    return {
        "nll": _nll_term(tr),
        "pose": _pose_term(tr, truth, heading_weight),
        "nees": jnp.mean(_log_anees_term(tr, truth) ** 2),
    }


def innovation_residuals(
    filt: EKFSLAM,
    params: ModelParams | NoiseParams,
    data: SimData | Measurements,
    *,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = None,
) -> tuple[Float[Array, " r"], Float[Array, ""]]:
    """Residuals ``r`` whose half squared norm is `innovation_nll` plus a constant, for
    least-squares solvers (Levenberg-Marquardt on whitened innovations).

    Per run and epoch: the whitened innovations ``L^-1 nu`` (``S = L L^T``; `EKFInfo.whitened`)
    and one log-determinant residual ``sqrt(2 sum_i (log L_ii + 30))`` over the updated rows
    ``i``, all scaled by ``1/sqrt(runs)``; then ``0.5 |r|^2 = nll + const`` exactly, so the
    least-squares minimiser is the maximum-likelihood estimate. (The offset 30 keeps the root
    real while every ``L_ii > e^-30``. Gauss-Newton's curvature of the log-determinant part is
    only approximate, so with noise parameters tuned LM converges more slowly than BFGS; for
    model parameters with the noise fixed the whitened innovations carry the curvature.)

    Arguments as `innovation_nll`, but `checkpoint_every` defaults to ``None``: least-squares
    solvers take the residuals' Jacobian in forward mode, which needs no rematerialisation.
    **Returns:** ``(residuals, nll)``: the flat residual vector
    and `innovation_nll`.
    """
    tr, _ = _traces(
        filt,
        params,
        data,
        pose=False,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
    )
    info = tr.info
    runs = info.loglik.shape[0]
    white = info.whitened  # (R, K, M, 2)
    n = jnp.sum(info.assoc >= 0, axis=-1).astype(white.dtype)  # updated observations
    sq = jnp.sum(white**2, axis=(-1, -2))
    logdet = -info.loglik - 0.5 * sq - n * math.log(2 * math.pi)  # sum_i log L_ii
    arg = 2.0 * (logdet + 2.0 * n * _LOGDET_OFFSET)
    pos = arg > 0
    ld = jnp.where(pos, jnp.sqrt(jnp.where(pos, arg, 1.0)), 0.0)  # double where: finite grads
    r = jnp.concatenate([white.reshape(-1), ld.reshape(-1)]) / math.sqrt(runs)
    return r, _nll_term(tr)


def _pose_residuals(filt, params, data, *, init_pose, init_cov, ce, heading_weight):
    tr, truth = _traces(
        filt, params, data, pose=True, init_pose=init_pose, init_cov=init_cov, checkpoint_every=ce
    )
    _need_truth(truth, "pose_loss")
    e = metrics.pose_error(truth.pose, tr.pose)
    e = e * jnp.asarray([1.0, 1.0, math.sqrt(heading_weight)], e.dtype)
    r = e.reshape(-1) * math.sqrt(2.0 / (e.shape[0] * e.shape[1]))  # 0.5 |r|^2 = pose_loss
    return r, 0.5 * jnp.sum(r**2)


def _nees_residuals(filt, params, data, *, init_pose, init_cov, ce):
    tr, truth = _traces(
        filt, params, data, pose=True, init_pose=init_pose, init_cov=init_cov, checkpoint_every=ce
    )
    _need_truth(truth, "nees_loss")
    d = _log_anees_term(tr, truth)
    r = d * math.sqrt(2.0 / d.shape[0])  # 0.5 |r|^2 = nees_loss
    return r, 0.5 * jnp.sum(r**2)


LOSSES: dict[str, Callable] = {"nll": innovation_nll, "pose": pose_loss, "nees": nees_loss}


# -- fitting ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of `fit`.

    - `params`: the fitted `ModelParams` (tuned leaves replaced, the others as given);
    - `init_params`: the starting point;
    - `loss_history` ``(num_steps,)``: the loss (in the units of the chosen loss, not the
      internally normalised objective) at the solver's current (last accepted) iterate after
      each step; entry 0 is the loss at `init_params` (the first step evaluates the start) and
      the last the loss at `params`; a rejected line-search trial repeats the previous value;
    - `num_steps`: solver steps taken; `result`: an `optimistix.RESULTS` (``successful``,
      ``nonlinear_max_steps_reached``, ``nonfinite``, ...), `message` its text;
    - `solution`: the `optimistix.Solution` (value: the tuned leaves);
    - `seconds`: wall time of the whole fit; `first_step_seconds`: of the first step
      (dominated by compilation).
    """

    params: ModelParams
    init_params: ModelParams
    loss_history: np.ndarray
    num_steps: int
    result: optx.RESULTS
    solution: optx.Solution
    seconds: float
    first_step_seconds: float

    @property
    def success(self) -> bool:
        return bool(self.result == optx.RESULTS.successful)

    @property
    def message(self) -> str:
        return "successful" if self.success else optx.RESULTS[self.result]

    @property
    def loss(self) -> float:
        """The loss at the fitted parameters."""
        return float(self.loss_history[-1])


class _Config(eqx.Module):
    loss: Any = eqx.field(static=True)
    least_squares: bool = eqx.field(static=True)
    checkpoint_every: Any = eqx.field(static=True)
    heading_weight: float = eqx.field(static=True)


def _evaluate(y, args):
    """``(objective, loss)``: what the solver sees (the loss over `scale`; for least squares
    the residuals over ``sqrt(scale)``) and the loss in its own units."""
    filt, frozen, data, init_pose, init_cov, scale, cfg = args
    params = eqx.combine(y, frozen)
    kw = dict(init_pose=init_pose, init_cov=init_cov)
    ce = cfg.checkpoint_every
    if cfg.least_squares:
        if cfg.loss == "nll":
            r, loss = innovation_residuals(filt, params, data, checkpoint_every=ce, **kw)
        elif cfg.loss == "pose":
            r, loss = _pose_residuals(
                filt, params, data, ce=ce, heading_weight=cfg.heading_weight, **kw
            )
        elif cfg.loss == "nees":
            r, loss = _nees_residuals(filt, params, data, ce=ce, **kw)
        else:  # a callable returning residuals
            r = cfg.loss(filt, params, data)
            loss = 0.5 * jnp.sum(r**2)
        return r / jnp.sqrt(scale), loss
    if cfg.loss == "pose":
        loss = pose_loss(
            filt, params, data, heading_weight=cfg.heading_weight, checkpoint_every=ce, **kw
        )
    elif isinstance(cfg.loss, str):
        loss = LOSSES[cfg.loss](filt, params, data, checkpoint_every=ce, **kw)
    else:
        loss = cfg.loss(filt, params, data)
    return loss / scale, loss


@filter_jit
def _solver_init(solver, y, args, options):
    f_struct, aux_struct = jax.eval_shape(_evaluate, y, args)
    return solver.init(_evaluate, y, args, options, f_struct, aux_struct, frozenset())


@filter_jit
def _solver_step(solver, y, args, options, state):
    y, state, aux = solver.step(_evaluate, y, args, options, state, frozenset())
    done, result = solver.terminate(_evaluate, y, args, options, state, frozenset())
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(y)]))
    result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
    # The loss at the accepted iterate `y` (optimistix's quasi-Newton and Gauss-Newton states
    # keep it as `state.aux`; otherwise evaluate it).
    current = state.aux if hasattr(state, "aux") else _evaluate(y, args)[1]
    return y, state, aux, current, done, result


@filter_jit
def _solver_postprocess(solver, y, aux, args, options, state, result):
    return solver.postprocess(_evaluate, y, aux, args, options, state, frozenset(), result)


def fit(
    filt: EKFSLAM,
    init_params: ModelParams | NoiseParams,
    data: SimData | Measurements,
    *,
    loss: str | Callable = "nll",
    tune: PyTree[bool] | Callable | None = None,
    solver: optx.AbstractMinimiser | optx.AbstractLeastSquaresSolver | None = None,
    max_steps: int = 100,
    throw: bool = False,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
    heading_weight: float = 1.0,
    options: dict[str, Any] | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> FitResult:
    """Fit filter parameters to a batch of runs by gradient-based optimisation.

    The solver is driven step by step through optimistix's ``init``/``step``/``terminate``/
    ``postprocess`` interface (each step one compiled call, compiled once) so that the loss at
    every iterate is recorded; the result is the same as `optimistix.minimise` /
    `optimistix.least_squares` with the same solver.

    **Arguments:**

    - `filt`: the base filter (`EKFSLAM`); its own models and sensor are wrapped by
      `ModelParams.apply`.
    - `init_params`: the starting `ModelParams` (a `NoiseParams` is taken with the filter's
      wheelbase and zero biases).
    - `data`: the runs: `SimData` (simulated, with truth) or `Measurements` (e.g. a real log;
      only ``loss="nll"``), one run or a batch with a leading run axis.
    - `loss`: ``"nll"`` (`innovation_nll`, no ground truth needed), ``"pose"`` (`pose_loss`),
      ``"nees"`` (`nees_loss`), or a callable ``loss(filter, params, data)`` returning a scalar
      (a residual vector for least-squares solvers). With a least-squares solver, ``"nll"``
      uses the whitened innovations of `innovation_residuals`.
    - `tune`: which leaves of the parameters to fit: a boolean filter spec as for
      `equinox.partition` (see `tune_spec`), or a ``where`` function as for `equinox.tree_at`
      (``lambda p: (p.noise, p.steering_bias)``). Default: the four noise sigmas.
    - `solver`: an `optimistix` minimiser (default ``optx.BFGS(rtol=1e-6, atol=1e-6)``) or
      least-squares solver (e.g. ``optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)``). For
      ``loss="nll"`` the objective it sees is the NLL per observation (divided by the mean
      number of valid observations per run; least squares: residuals over its square root),
      so tolerances do not depend on the amount of data; other losses are means already.
    - `max_steps`: the most solver steps.
    - `throw`: raise a `RuntimeError` if the solver fails (non-finite values, out of steps);
      with ``False`` (default) read `FitResult.result`.
    - `init_pose`, `init_cov`: the filter's initial pose estimate (default zero, zero cov).
    - `checkpoint_every`: rematerialisation segment for `run_filter` (``"auto"``:
      `default_checkpoint`, about ``sqrt(K)``, where the solver differentiates in reverse mode
      (minimisers by default); ``None`` where it does so in forward mode (least-squares
      solvers by default, optimistix option ``jac="fwd"``), which stores nothing to
      rematerialise and is not available for a run set up for reverse mode).
    - `heading_weight`: for ``loss="pose"``.
    - `options`: passed to the solver (e.g. ``{"autodiff_mode": "fwd"}``).
    - `progress`: called as ``progress(step, loss)`` after every step.

    **Returns:** a `FitResult`.
    """
    t_start = time.perf_counter()
    if isinstance(init_params, NoiseParams):
        init_params = ModelParams.from_filter(filt, init_params)
    if not isinstance(init_params, ModelParams):
        raise TypeError(f"fit: init_params must be ModelParams or NoiseParams, got {init_params!r}")
    if not (isinstance(loss, str) and loss in LOSSES) and not callable(loss):
        raise ValueError(f"fit: loss must be one of {sorted(LOSSES)} or a callable, got {loss!r}")
    if int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"fit: max_steps must be a positive integer, got {max_steps!r}")
    if solver is None:
        solver = optx.BFGS(rtol=1e-6, atol=1e-6)
    least_squares = isinstance(solver, optx.AbstractLeastSquaresSolver)
    if not least_squares and not isinstance(solver, optx.AbstractMinimiser):
        raise TypeError("fit: solver must be an optimistix minimiser or least-squares solver")
    if loss in ("pose", "nees") and not isinstance(data, SimData):
        raise ValueError(f"fit: loss={loss!r} needs ground truth: pass a jaxslam.SimData")
    options = {} if options is None else dict(options)
    # Forward-mode solvers (optimistix's least squares by default) need no rematerialisation,
    # and a run set up for reverse mode (`run_filter`'s checkpoint_every) has no forward mode.
    if least_squares:
        forward_mode = options.get("jac", "fwd") == "fwd"
    else:
        forward_mode = options.get("autodiff_mode", "bwd") == "fwd"
    if forward_mode and checkpoint_every == "auto":
        checkpoint_every = None
    elif forward_mode and checkpoint_every is not None:
        raise ValueError(
            f"fit: checkpoint_every={checkpoint_every!r} sets the filter up for reverse-mode "
            "derivatives, but this solver differentiates in forward mode (optimistix option "
            f"{'jac' if least_squares else 'autodiff_mode'}='fwd'): pass checkpoint_every=None "
            "or 'auto'"
        )
    spec = _resolve_spec(init_params, tune)
    y0, frozen = eqx.partition(init_params, spec)
    if not jax.tree.leaves(y0):
        raise ValueError("fit: `tune` selects no parameters")
    y0 = jax.tree.map(lambda a: jnp.asarray(a, dtype=float), y0)
    cfg = _Config(loss, least_squares, checkpoint_every, float(heading_weight))
    dtype = jax.tree.leaves(y0)[0].dtype
    pose0 = None if init_pose is None else jnp.asarray(init_pose, dtype)
    cov0 = None if init_cov is None else jnp.asarray(init_cov, dtype)
    # Normalise the objective so that tolerances mean the same on any amount of data: the
    # likelihood per observation (the supervised losses are means already).
    scale = 1.0
    if loss == "nll":
        meas, _ = _batch(data)
        scale = max(float(np.sum(np.asarray(meas.valid))) / meas.valid.shape[0], 1.0)
    args = (filt, frozen, data, pose0, cov0, jnp.asarray(scale, dtype), cfg)

    history = []
    state = _solver_init(solver, y0, args, options)
    y = y0
    done, result = False, optx.RESULTS.successful
    steps = 0
    first_step_seconds = float("nan")
    while steps < max_steps:
        t0 = time.perf_counter()
        y, state, aux, current, done_a, result = _solver_step(solver, y, args, options, state)
        steps += 1
        done = bool(done_a)
        if steps == 1:
            first_step_seconds = time.perf_counter() - t0
        history.append(float(current))
        if progress is not None:
            progress(steps, history[-1])
        if done or result != optx.RESULTS.successful:
            break
    if not done and result == optx.RESULTS.successful:
        result = optx.RESULTS.nonlinear_max_steps_reached
    y, aux, stats = _solver_postprocess(solver, y, current, args, options, state, result)
    solution = optx.Solution(
        value=y,
        result=result,
        aux=aux,
        stats={"num_steps": steps, "max_steps": max_steps, **stats},
        state=state,
    )
    out = FitResult(
        params=eqx.combine(y, frozen),
        init_params=init_params,
        loss_history=np.asarray(history),
        num_steps=steps,
        result=result,
        solution=solution,
        seconds=time.perf_counter() - t_start,
        first_step_seconds=first_step_seconds,
    )
    if throw and not out.success:
        raise RuntimeError(f"fit: the solver failed after {steps} steps: {out.message}")
    return out


# -- simulation with biases, evaluation, the CLI job ----------------------------------------------


@functools.partial(eqx.filter_jit, compiler_options=SIMULATOR_COMPILER_OPTIONS)
def _simulate_runs(keys, scenario, noise, steering_bias, range_bias):
    data = jax.vmap(simulate, (0, None, None))(keys, scenario, noise)
    m = data.measurements
    controls = m.controls.at[..., 1].add(steering_bias)
    z = jnp.where(m.valid[..., None], m.z.at[..., 0].add(range_bias), m.z)
    m = eqx.tree_at(lambda a: (a.controls, a.z), m, (controls, z))
    return SimData(m, data.truth)


def simulate_runs(
    key: PRNGKeyArray,
    scenario: Scenario,
    runs: int,
    *,
    noise: NoiseParams | None = None,
    steering_bias: float = 0.0,
    range_bias: float = 0.0,
) -> SimData:
    """`runs` simulated runs of `scenario` (``jax.random.split(key, runs)``), optionally with a
    constant steering offset added to the filter's controls and a range offset added to the
    observations (the conventions of `SteeringBias` and `RangeBias`; truth is unchanged)."""
    if int(runs) != runs or runs < 1:
        raise ValueError(f"simulate_runs: runs must be a positive integer, got {runs!r}")
    noise = scenario.noise() if noise is None else noise
    dtype = scenario.course_poses.dtype
    return _simulate_runs(
        jr.split(key, int(runs)),
        scenario,
        noise,
        jnp.asarray(steering_bias, dtype),
        jnp.asarray(range_bias, dtype),
    )


@filter_jit
def _consistency(filt, params, data, init_pose):
    tr, truth = _traces(
        filt, params, data, pose=True, init_pose=init_pose, init_cov=None, checkpoint_every=None
    )
    e = metrics.pose_error(truth.pose, tr.pose)
    nees = metrics.nees(e, tr.pose_cov)
    return jnp.mean(nees, axis=0), jnp.sqrt(jnp.mean(jnp.sum(e[..., :2] ** 2, -1), axis=0))


def consistency(
    filt: EKFSLAM, params: ModelParams | NoiseParams, data: SimData, *, init_pose=None
) -> dict[str, np.ndarray]:
    """Average pose NEES ``anees (K,)`` over the runs and position RMSE ``rmse (K,)`` of the
    filter with `params` on the runs of `data` (forward only)."""
    anees, rmse = _consistency(filt, params, data, None if init_pose is None else init_pose)
    return {"anees": np.asarray(anees), "rmse": np.asarray(rmse)}


def reference_dict(params: ModelParams) -> dict[str, float]:
    """`ModelParams` of the reference vehicle and sensor in the reference's units (m/s, deg,
    m, deg, m, deg, m)."""
    c, o = np.asarray(params.noise.control_std), np.asarray(params.noise.obs_std)
    d = {
        "sigma_v": float(c[0]),
        "sigma_steer_deg": math.degrees(c[1]),
        "sigma_range": float(o[0]),
        "sigma_bearing_deg": math.degrees(o[1]),
        "steering_bias_deg": math.degrees(float(params.steering_bias)),
        "range_bias": float(params.range_bias),
    }
    if params.wheelbase is not None:
        d["wheelbase"] = float(params.wheelbase)
    return d


def tune_job(
    scenario: Scenario,
    *,
    runs: int,
    seed: int,
    out_dir: str | os.PathLike,
    association: str = "known",
    start_factor: float = 3.0,
    fit_steering_bias: bool = False,
    fit_range_bias: bool = False,
    fit_wheelbase: bool = False,
    steering_bias_deg: float = 0.0,
    range_bias: float = 0.0,
    init_wheelbase: float | None = None,
    loss: str = "nll",
    solver: str = "bfgs",
    max_steps: int = 100,
    eval_runs: int | None = None,
    capacity: int | None = None,
    data: SimData | Measurements | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> dict[str, Any]:
    """The ``jaxslam tune`` job: fit the filter's noise (and optionally model) parameters and
    report the filter before and after.

    By default it simulates `runs` runs of `scenario` with its true noise plus the given biases
    (``jax.random.split(jax.random.key(seed), runs)``), starts from every sigma times
    `start_factor`, zero biases and the scenario's wheelbase (or `init_wheelbase`), fits, and
    evaluates the initial, fitted and true parameters on `eval_runs` fresh runs (default
    `runs`): average pose NEES with its chi-square band and position RMSE. With `data` (a log:
    `Measurements`, or `SimData`) it fits on those runs instead (`runs` is then ignored and
    the truth is unknown: ``"true"`` is ``null``), and, without ground truth, reports the
    normalised innovation squared per degree of freedom on the log instead of the NEES.

    Writes, atomically, ``out_dir/tune.json`` (true, initial and fitted parameters in the
    reference's units, loss history, iterations, seconds, solver result, before/after
    statistics) and ``out_dir/tune.png`` (loss curve; NEES, or NIS for a log, before and after).
    Returns the JSON object.

    **Arguments:** `association` ``"known"`` or ``"nn"``; `loss` ``"nll"``, ``"pose"`` or
    ``"nees"`` (the last two need ground truth); `solver` ``"bfgs"`` or ``"lm"``
    (Levenberg-Marquardt on whitened innovations); `steering_bias_deg`, `range_bias` (m): the
    true biases of the simulated data; `fit_*`: also tune those model parameters; `capacity`:
    landmark slots (default: `EKFSLAM.from_scenario`'s); `progress(step, loss)`: called after
    every solver step.
    """
    from . import __version__
    from ._io import write_json

    if data is None and (int(runs) != runs or runs < 1):
        raise ValueError(f"tune_job: runs must be a positive integer, got {runs!r}")
    if not start_factor > 0:
        raise ValueError(f"tune_job: start_factor must be > 0, got {start_factor}")
    solvers = {
        "bfgs": lambda: optx.BFGS(rtol=1e-6, atol=1e-6),
        "lm": lambda: optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6),
    }
    if solver not in solvers:
        raise ValueError(f"tune_job: solver must be one of {sorted(solvers)}, got {solver!r}")
    t0 = time.perf_counter()
    filt = EKFSLAM.from_scenario(scenario, capacity=capacity, association=association)
    pose0 = jnp.asarray(scenario.params["start_pose"], dtype=scenario.course_poses.dtype)
    true = ModelParams.from_filter(
        filt,
        scenario.noise(),
        steering_bias=math.radians(steering_bias_deg),
        range_bias=range_bias,
    )
    f = float(start_factor)
    wb = true.wheelbase if init_wheelbase is None else init_wheelbase
    init = ModelParams(
        NoiseParams(true.noise.log_control_std + math.log(f), true.noise.log_obs_std + math.log(f)),
        None if true.wheelbase is None else wb,
    )
    spec = tune_spec(
        init, wheelbase=fit_wheelbase, steering_bias=fit_steering_bias, range_bias=fit_range_bias
    )
    key = jr.key(seed)
    sim = dict(steering_bias=math.radians(steering_bias_deg), range_bias=range_bias)
    simulated = data is None
    if simulated:
        data = simulate_runs(key, scenario, runs, **sim)
    runs = int(_batch(data)[0].controls.shape[0])
    res = fit(
        filt,
        init,
        data,
        loss=loss,
        tune=spec,
        solver=solvers[solver](),
        max_steps=max_steps,
        init_pose=pose0,
        progress=progress,
    )
    fitted_d = reference_dict(res.params)
    out: dict[str, Any] = {
        "jaxslam_version": __version__,
        "command": "tune",
        "data": "simulated" if simulated else "given",
        "runs": runs,
        "seed": int(seed),
        "association": association,
        "loss": loss,
        "solver": solver,
        "start_factor": f,
        "tuned": {
            "noise": True,
            "wheelbase": bool(fit_wheelbase),
            "steering_bias": bool(fit_steering_bias),
            "range_bias": bool(fit_range_bias),
        },
        "true": reference_dict(true) if simulated else None,
        "initial": reference_dict(init),
        "fitted": fitted_d,
        "loss_initial": float(res.loss_history[0]),
        "loss_final": res.loss,
        "loss_history": [float(x) for x in res.loss_history],
        "iterations": res.num_steps,
        "result": res.message,
        "success": res.success,
        "fit_seconds": res.seconds,
        "first_step_seconds": res.first_step_seconds,
    }
    if simulated:
        true_d = out["true"]
        out["relative_error"] = {
            k: fitted_d[k] / true_d[k] - 1
            for k in fitted_d
            if k.startswith("sigma") or k == "wheelbase"
        }
        eval_runs = runs if eval_runs is None else int(eval_runs)
        eval_data = simulate_runs(jr.fold_in(key, 1), scenario, eval_runs, **sim)
        curves = {
            name: consistency(filt, q, eval_data, init_pose=pose0)
            for name, q in (("before", init), ("after", res.params), ("true", true))
        }
        band = metrics.nees_band(eval_runs, 3)
        out["eval_runs"] = eval_runs
        out["nees_band"] = list(band)
        for name, c in curves.items():
            out[name if name != "true" else "true_params"] = {
                "anees_pose": float(np.nanmean(c["anees"])),
                "fraction_inside_band": metrics.fraction_inside(c["anees"], band),
                "rmse_position": float(np.sqrt(np.nanmean(c["rmse"] ** 2))),
            }
        series = {"before (initial)": curves["before"]["anees"]}
        series["after (fitted)"] = curves["after"]["anees"]
        ylabel, ref = "average pose NEES (3 dof)", 3.0
    else:
        nis = {
            name: _nis_per_dof(filt, q, data, pose0)
            for name, q in (("before", init), ("after", res.params))
        }
        band = None
        for name, v in nis.items():
            out[name] = {"nis_per_dof": float(np.nansum(v[0]) / max(np.sum(v[1]), 1))}
        series = {
            "before (initial)": nis["before"][0] / np.maximum(nis["before"][1], 1),
            "after (fitted)": nis["after"][0] / np.maximum(nis["after"][1], 1),
        }
        ylabel, ref = "NIS per degree of freedom (mean over runs)", 1.0
    out["scenario"] = scenario.config
    out["seconds"] = time.perf_counter() - t0
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "tune.json"), _finite(out))
    K = _batch(data)[0].controls.shape[1]
    times = scenario.epoch_times if K == scenario.num_epochs else np.arange(1, K + 1)
    plot_tuning(
        os.path.join(out_dir, "tune.png"),
        res.loss_history,
        times,
        series,
        band,
        ylabel=ylabel,
        reference=ref,
        title=f"{runs} runs, {association} association, loss {loss}, {solver}",
    )
    return out


@filter_jit
def _nis_sums(filt, params, data, init_pose):
    tr, _ = _traces(
        filt, params, data, pose=False, init_pose=init_pose, init_cov=None, checkpoint_every=None
    )
    info = tr.info
    nis = jnp.sum(info.whitened**2, axis=(-1, -2))  # joint NIS of each epoch
    dof = 2 * jnp.sum(info.assoc >= 0, axis=-1)
    return jnp.sum(nis, axis=0), jnp.sum(dof, axis=0)


def _nis_per_dof(filt, params, data, init_pose):
    """Per epoch: the joint NIS summed over runs and the degrees of freedom it has."""
    a, b = _nis_sums(filt, params, data, init_pose)
    return np.asarray(a), np.asarray(b)


def _finite(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def plot_tuning(
    path,
    loss_history,
    times,
    series: dict[str, np.ndarray],
    band=None,
    *,
    ylabel="average pose NEES (3 dof)",
    reference=3.0,
    title="",
):
    """Two panels: the loss per solver step, and consistency curves (NEES with its chi-square
    `band`, or NIS) before and after tuning."""
    from . import plot

    plt = plot.plt
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
    h = np.asarray(loss_history)
    a1.plot(np.arange(len(h)), h, "o-", ms=3)
    a1.set_xlabel("solver step")
    a1.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
    a1.set_ylabel("loss")
    a1.set_title("loss")
    a1.grid(alpha=0.3)
    for label, a in series.items():
        a2.plot(times, a, lw=1, label=label)
    if band is not None:
        a2.axhspan(band[0], band[1], color="tab:green", alpha=0.2, label="95% band")
    a2.axhline(reference, color="k", lw=0.5, ls="--")
    a2.set_yscale("log")
    a2.set_xlabel("time (s)")
    a2.set_ylabel(ylabel)
    a2.set_title("before and after tuning")
    a2.legend(loc="best", fontsize=8)
    a2.grid(alpha=0.3, which="both")
    if title:
        fig.suptitle(title)
    plot.save(fig, path)
