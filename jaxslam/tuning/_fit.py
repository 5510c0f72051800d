"""`fit`: minimise a loss with an optimistix solver, recording the loss at every step."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import ArrayLike, PyTree

from .._xla import filter_jit
from ..filters import EKFSLAM
from ..models import NoiseParams
from ..sim import Measurements, SimData
from ._losses import (
    LOSSES,
    _nees_residuals,
    _pose_residuals,
    as_batch,
    innovation_residuals,
    pose_loss,
)
from ._params import ModelParams, _resolve_spec


@dataclasses.dataclass(frozen=True)
class FitStep:
    """What `fit` reports after each solver step (its `progress` callback).

    - `step`: steps taken (1-based); `loss`: the loss at the current (last accepted) iterate,
      in the loss's own units; `grad_norm`: the Euclidean norm of the gradient of the
      objective the solver sees (the loss per observation for ``"nll"``), w.r.t. the tuned
      leaves, at that iterate (NaN where the solver keeps none); `params`: the current
      `ModelParams`; `seconds`: since the fit began.
    """

    step: int
    loss: float
    grad_norm: float
    params: ModelParams
    seconds: float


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
    return y, state, aux, current, _grad_norm(state), done, result


def _grad_norm(state):
    """The gradient norm at the solver's current iterate, from its state (NaN if none)."""
    f_info = getattr(state, "f_info", None)
    if hasattr(f_info, "compute_grad"):  # least squares: J^T r
        g = f_info.compute_grad()
    else:
        g = getattr(f_info, "grad", None)
    leaves = jax.tree.leaves(g)
    if not leaves:
        return jnp.asarray(jnp.nan)
    return jnp.sqrt(sum(jnp.sum(jnp.square(a)) for a in leaves))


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
    progress: Callable[[FitStep], None] | None = None,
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
      (a residual vector for least-squares solvers), used as it is: give it a scale of order
      one (a mean, or a sum over the observations divided by their number), since the
      solver's tolerances and first step are absolute. With a least-squares solver, ``"nll"``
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
    - `progress`: called as ``progress(FitStep(...))`` after every step (step, loss,
      gradient norm, current parameters, seconds).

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
        meas, _ = as_batch(data)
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
        y, state, aux, current, gnorm, done_a, result = _solver_step(
            solver, y, args, options, state
        )
        steps += 1
        done = bool(done_a)
        if steps == 1:
            first_step_seconds = time.perf_counter() - t0
        history.append(float(current))
        if progress is not None:
            now = time.perf_counter() - t_start
            progress(FitStep(steps, history[-1], float(gnorm), eqx.combine(y, frozen), now))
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
