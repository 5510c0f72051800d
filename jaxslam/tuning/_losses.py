"""The losses `fit` minimises: plain differentiable functions of ``(filter, params, data)``
averaged over a batch of runs."""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .. import metrics
from ..filters import EKFSLAM, RUN_AXIS, AbstractFilter, SaveAt, default_checkpoint, run_filter
from ..models import NoiseParams
from ..sim import Measurements, SimData
from ._params import ModelParams

# Offset per observation row (one diagonal element of chol(S)) that keeps the log-determinant
# residual of `innovation_residuals` real: valid while every diagonal of chol(S) exceeds e^-30.
_LOGDET_OFFSET = 30.0


def as_batch(data):
    """`data` (a `SimData` or `Measurements`, one run or a batch) as ``(Measurements, Truth |
    None)`` with a leading run axis (added for a single run)."""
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


def _resolve(filt, params):
    if isinstance(params, NoiseParams):
        return filt, params
    if isinstance(params, ModelParams):
        return params.apply(filt)
    raise TypeError(f"tuning: params must be ModelParams or NoiseParams, got {type(params)}")


def batch_traces(
    filt, params, data, *, pose=True, init_pose=None, init_cov=None, checkpoint_every=None, key=None
):
    """`run_filter` vmapped over the runs of `data` (`as_batch`), the one trace call the
    losses share: ``(Trace, Truth | None)``, the trace with a leading run axis. `params`: a
    `NoiseParams` or a `ModelParams` (applied to `filt`); `pose`: save the poses;
    `checkpoint_every`: as `run_filter`'s, or ``"auto"`` (`default_checkpoint`); a filter that
    samples runs run ``r`` with ``jax.random.split(key, runs)[r]``."""
    filt, noise = _resolve(filt, params)
    meas, truth = as_batch(data)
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
    tr, _ = batch_traces(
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
    tr, _ = batch_traces(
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
    tr, truth = batch_traces(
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
    tr, truth = batch_traces(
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
    tr, truth = batch_traces(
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
    tr, _ = batch_traces(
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
    tr, truth = batch_traces(
        filt, params, data, pose=True, init_pose=init_pose, init_cov=init_cov, checkpoint_every=ce
    )
    _need_truth(truth, "pose_loss")
    e = metrics.pose_error(truth.pose, tr.pose)
    e = e * jnp.asarray([1.0, 1.0, math.sqrt(heading_weight)], e.dtype)
    r = e.reshape(-1) * math.sqrt(2.0 / (e.shape[0] * e.shape[1]))  # 0.5 |r|^2 = pose_loss
    return r, 0.5 * jnp.sum(r**2)


def _nees_residuals(filt, params, data, *, init_pose, init_cov, ce):
    tr, truth = batch_traces(
        filt, params, data, pose=True, init_pose=init_pose, init_cov=init_cov, checkpoint_every=ce
    )
    _need_truth(truth, "nees_loss")
    d = _log_anees_term(tr, truth)
    r = d * math.sqrt(2.0 / d.shape[0])  # 0.5 |r|^2 = nees_loss
    return r, 0.5 * jnp.sum(r**2)


LOSSES: dict[str, Callable] = {"nll": innovation_nll, "pose": pose_loss, "nees": nees_loss}
