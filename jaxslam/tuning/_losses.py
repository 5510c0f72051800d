"""The losses `fit` minimises: plain differentiable functions of ``(filter, params, data)``
averaged over a batch of runs."""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, PRNGKeyArray

from .. import metrics
from ..filters import (
    EKFSLAM,
    RUN_AXIS,
    AbstractFilter,
    Known,
    SaveAt,
    default_checkpoint,
    run_filter,
)
from ..models import NoiseParams
from ..sim import Measurements, SimData
from ._params import ModelParams

# Offset per observation row (one diagonal element of chol(S)) that keeps the log-determinant
# residual of `innovation_residuals` real: valid while every diagonal of chol(S) exceeds e^-30.
_LOGDET_OFFSET = 30.0
# Offset per observation that keeps the mixture residual of `innovation_residuals` real: valid
# while every observation's log density is below 60 (a 2-d density below e^60).
_MIXTURE_OFFSET = 60.0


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


LIKELIHOOD_GATE_PROBABILITY = 0.999
"""The chi-square probability of the accept gate the likelihood losses widen a gated
association to (``likelihood_gate="auto"``): 13.8 for 2-d observations."""


def likelihood_filter(filt, likelihood_gate: float | str | None = "auto"):
    """`filt` with its association's gates widened to `likelihood_gate` for evaluating the
    likelihood (``"auto"``: the chi-square quantile `LIKELIHOOD_GATE_PROBABILITY` for the
    sensor's dimension; ``None``: unchanged).

    A tight accept gate (the reference's 4 keeps 86 % of a consistent filter's observations)
    makes the filter update with less of the data, and the likelihood of its predictions then
    favours the noise that discards less: on simulated runs with nearest neighbour at gate 4,
    fits from different starts end anywhere between 0.36x and 2.3x the true steering noise.
    Evaluated by a filter that updates with every observation a landmark explains (99.9 %),
    the same fits agree with known association to 1-6 %."""
    if not hasattr(filt, "association"):
        return filt
    if (
        not isinstance(filt.association, Known)
        and filt.association.log_clutter(filt.sensor) is None
    ):
        raise ValueError(
            f"the likelihood of all observations under {type(filt.association).__name__} needs "
            "the density of an observation no landmark explains: "
            f"{type(filt.sensor).__name__} defines no footprint(); define one, or give the "
            "association a clutter_density (e.g. NearestNeighbour(clutter_density=...))"
        )
    if likelihood_gate is None:
        return filt
    if likelihood_gate == "auto":
        likelihood_gate = metrics.chi2_ppf(LIKELIHOOD_GATE_PROBABILITY, filt.sensor.obs_dim)
    assoc = filt.association.with_likelihood_gate(float(likelihood_gate))
    return eqx.tree_at(lambda f: f.association, filt, assoc)


def _need_truth(truth, name):
    if truth is None:
        raise ValueError(f"{name}: needs ground truth: pass a jaxslam.SimData, not Measurements")


# The reductions, shared by every public loss (so testing one path tests them all).


def _scan_loglik(info):
    """Per run and epoch: the log-likelihood of all the scan's observations where the filter
    reports it (`EKFInfo.scan_loglik`), else the filter's own `loglik` (a particle filter's
    marginal-likelihood increment)."""
    return getattr(info, "scan_loglik", info.loglik)


def _nll_term(tr):
    return -jnp.mean(jnp.sum(_scan_loglik(tr.info), axis=-1))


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
    likelihood_gate: float | str | None = "auto",
) -> Float[Array, ""]:
    """The negative log-likelihood of all the observations, ``-sum_k log p(z_k | z_1:k-1,
    u_1:k, params)`` (the prediction-error decomposition, up to the EKF's linearisation),
    averaged over the runs of a batch. Needs no ground truth. Every valid observation enters
    (`EKFInfo.scan_loglik`, `jaxslam.filters.AbstractAssociation.scan_loglik`):

    - known association: the joint innovation density ``log N(nu_k; 0, S_k)`` of the
      re-observations, plus the constant new-landmark density of each first sighting;
    - nearest neighbour or JCBB: each observation's density under the predicted map, the
      mixture ``kappa + sum_j N(z; zhat_j, S_j)`` over the mapped landmarks and a new-landmark
      or clutter density ``kappa`` (uniform over the sensor's footprint unless the
      association sets `clutter_density`). The mixture is smooth in the noise, and no
      observation drops out of it, so shrinking the noise cannot explain the data better by
      gating more of it away. The observations of one scan enter by their individual
      (marginal) densities, a composite likelihood: its maximiser is still consistent.

    The filter's own association decisions (which landmark it updates, which it starts) are
    made on the forward pass and held fixed for the gradient. A gated association is
    evaluated with its accept gate widened to `likelihood_gate` (`likelihood_filter`): a
    filter that discards observations a landmark explains predicts the rest worse, and the
    likelihood would then favour noise that discards less.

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
    - `likelihood_gate`: the smallest accept gate a gated association is evaluated with
      (``"auto"``: the chi-square 99.9 % quantile, 13.8 for 2-d observations; ``None``: the
      filter's own gates).

    **Returns:** a scalar.
    """
    tr, _ = batch_traces(
        likelihood_filter(filt, likelihood_gate),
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
    from one filter pass over `data` (`SimData`). Arguments as those functions. The one pass
    is the filter's as given: with a gated association its ``"nll"`` is evaluated at the
    filter's own gates (`innovation_nll` widens them, `likelihood_filter`)."""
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
    likelihood_gate: float | str | None = "auto",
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

    With a gated association (nearest neighbour, JCBB) the likelihood is not a sum of squares:
    the residuals are then one per run and epoch, ``sqrt(2 (60 n - scan_loglik))`` over its
    ``n`` valid observations (again ``0.5 |r|^2 = nll + const``; Gauss-Newton's curvature of
    it is poor, so prefer BFGS there).

    Arguments as `innovation_nll`, but `checkpoint_every` defaults to ``None``: least-squares
    solvers take the residuals' Jacobian in forward mode, which needs no rematerialisation.
    **Returns:** ``(residuals, nll)``: the flat residual vector
    and `innovation_nll`.
    """
    filt = likelihood_filter(filt, likelihood_gate)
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
    if not isinstance(filt.association, Known):  # one residual per observation of the mixture
        meas, _ = as_batch(data)
        n_valid = jnp.sum(meas.valid, axis=-1).astype(info.scan_loglik.dtype)
        arg = 2.0 * (_MIXTURE_OFFSET * n_valid - info.scan_loglik)
        pos = arg > 0
        r = jnp.where(pos, jnp.sqrt(jnp.where(pos, arg, 1.0)), 0.0).reshape(-1)
        return r / math.sqrt(runs), _nll_term(tr)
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


class GroundTruthFixes(eqx.Module):
    """Ground-truth positions (GPS, motion capture) at times between a run's epochs, for
    `ate_loss`: the estimate at a fix is the filter's positions at the epochs before and after
    it, interpolated linearly in time (`at_epochs` computes the indices once, in numpy).

    - `index` ``(G,)``: the epoch at or before each fix; `weight` ``(G,)``: the weight of the
      epoch after it; `xy` ``(G, 2)``: the fixes; `t` ``(G,)``: their times.
    """

    index: Int[Array, " G"]
    weight: Float[Array, " G"]
    xy: Float[Array, "G 2"]
    t: Float[Array, " G"]

    @classmethod
    def at_epochs(cls, epoch_t: ArrayLike, t: ArrayLike, xy: ArrayLike) -> GroundTruthFixes:
        """The fixes ``(t, xy)`` that lie within the epochs' span ``[epoch_t[0],
        epoch_t[-1]]`` (the others are left out; `t` increasing)."""
        et, t, xy = np.asarray(epoch_t, float), np.asarray(t, float), np.asarray(xy, float)
        if et.ndim != 1 or len(et) < 2:
            raise ValueError(f"GroundTruthFixes: need >= 2 epoch times, got shape {et.shape}")
        if xy.ndim != 2 or xy.shape[1] < 2 or xy.shape[0] != t.shape[0]:
            raise ValueError(
                f"GroundTruthFixes: want t (G,), xy (G, 2+), got {t.shape}, {xy.shape}"
            )
        inside = (t >= et[0]) & (t <= et[-1])
        if inside.sum() < 3:
            raise ValueError(
                f"GroundTruthFixes: {int(inside.sum())} fixes lie within the epochs "
                f"[{et[0]}, {et[-1]}]; an aligned trajectory error needs at least 3"
            )
        t, xy = t[inside], xy[inside, :2]
        i = np.clip(np.searchsorted(et, t, side="right") - 1, 0, len(et) - 2)
        w = np.clip((t - et[i]) / np.maximum(et[i + 1] - et[i], 1e-12), 0.0, 1.0)
        return cls(jnp.asarray(i, jnp.int32), jnp.asarray(w), jnp.asarray(xy), jnp.asarray(t))

    def positions(self, pose: Float[Array, "K 3"]) -> Float[Array, "G 2"]:
        """The estimate at the fixes from the epochs' poses."""
        p = pose[:, :2]
        w = self.weight[:, None].astype(p.dtype)
        return (1 - w) * p[self.index] + w * p[self.index + 1]

    def covariances(self, pose_cov: Float[Array, "K 3 3"]) -> Float[Array, "G 2 2"]:
        """The estimate's position covariance at the fixes, interpolated as `positions`."""
        c = pose_cov[:, :2, :2]
        w = self.weight[:, None, None].astype(c.dtype)
        return (1 - w) * c[self.index] + w * c[self.index + 1]


def align_se2(ref: Float[Array, "G 2"], est: Float[Array, "G 2"]) -> Float[Array, "G 2"]:
    """`est` moved onto `ref` by the least-squares rotation and translation (Umeyama 1991
    without scale, as `jaxslam.evaluation.align`'s ``"se2"``), differentiably."""
    rot, mr, me = _se2_fit(ref, est)
    return (est - me) @ rot.T + mr


def _se2_fit(ref, est):
    """The rotation and the two centroids of `align_se2`."""
    mr, me = jnp.mean(ref, axis=0), jnp.mean(est, axis=0)
    a, b = ref - mr, est - me
    h = b.T @ a  # sum_i b_i a_i^T
    theta = jnp.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s_ = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s_]), jnp.stack([s_, c])]), mr, me


def ate_loss(
    filt: EKFSLAM,
    params: ModelParams | NoiseParams,
    data: Measurements,
    fixes: GroundTruthFixes,
    *,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
) -> Float[Array, ""]:
    """Supervised on a log with ground truth: the mean squared absolute trajectory error
    (m^2) at the `fixes`, after the least-squares SE(2) alignment of the whole estimate onto
    them (`align_se2`); its square root is the ATE of Sturm et al. (2012) at those fixes,
    with the estimate interpolated between epochs (`GroundTruthFixes`). Differentiates
    through the filter and the alignment. `data`: one run (``(K, ...)`` measurements);
    other arguments as `innovation_nll`."""
    tr, _ = batch_traces(
        filt,
        params,
        data,
        pose=True,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
    )
    if tr.pose.shape[0] != 1:
        raise ValueError(f"ate_loss: one run of measurements, got {tr.pose.shape[0]}")
    est = fixes.positions(tr.pose[0])
    aligned = align_se2(fixes.xy.astype(est.dtype), est)
    return jnp.mean(jnp.sum((fixes.xy - aligned) ** 2, axis=-1))


def position_nees_loss(
    filt: EKFSLAM,
    params: ModelParams | NoiseParams,
    data: Measurements,
    fixes: GroundTruthFixes,
    *,
    groundtruth_std: float = 0.0,
    init_pose: ArrayLike | None = None,
    init_cov: ArrayLike | None = None,
    checkpoint_every: int | tuple[int, ...] | None | str = "auto",
) -> Float[Array, ""]:
    """Supervised on a log with ground truth: NEES calibration of the position by the log
    score, the negative log-likelihood of the fixes under the filter's position estimate,
    per fix: ``mean_g (NEES_g / 2 + log det S_g / 2 + log 2 pi)``. ``NEES_g = e^T S^-1 e``,
    ``e`` the fix minus the estimate (interpolated between epochs, `GroundTruthFixes`) after
    the SE(2) alignment of `ate_loss`, ``S`` the filter's position covariance, rotated by the
    alignment, plus ``groundtruth_std^2 I`` (the fixes' own noise; 0: exact).

    Its minimum over a scale of the covariance has the average NEES at its 2 degrees of
    freedom, so it makes the NEES consistent; unlike a loss on the NEES alone (``(log ANEES -
    log 2)^2``), it also pays for a vague estimate, through ``log det S``, and so cannot be
    met by noise so large that the filter learns nothing (on Victoria Park that loss went to
    control sigmas of ~1000 m/s). Differentiates through the filter and the alignment.
    Arguments as `ate_loss`."""
    if not (math.isfinite(groundtruth_std) and groundtruth_std >= 0):
        raise ValueError(
            f"position_nees_loss: groundtruth_std must be finite and >= 0, got {groundtruth_std}"
        )
    tr, _ = batch_traces(
        filt,
        params,
        data,
        pose=True,
        init_pose=init_pose,
        init_cov=init_cov,
        checkpoint_every=checkpoint_every,
    )
    if tr.pose.shape[0] != 1:
        raise ValueError(f"position_nees_loss: one run of measurements, got {tr.pose.shape[0]}")
    nees, logdet = _position_nees(tr.pose[0], tr.pose_cov[0], fixes, groundtruth_std)
    return jnp.mean(0.5 * nees + 0.5 * logdet) + math.log(2 * math.pi)


def _position_nees(pose, pose_cov, fixes, groundtruth_std):
    """The position NEES at the fixes after the SE(2) alignment, and ``log det S``."""
    est = fixes.positions(pose)
    ref = fixes.xy.astype(est.dtype)
    rot, mr, me = _se2_fit(ref, est)
    e = ref - ((est - me) @ rot.T + mr)
    S = rot @ fixes.covariances(pose_cov) @ rot.T
    S = S + groundtruth_std**2 * jnp.eye(2, dtype=S.dtype)
    L = jnp.linalg.cholesky(S)
    w = jax.scipy.linalg.solve_triangular(L, e[..., None], lower=True)[..., 0]
    logdet = 2 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return jnp.sum(w**2, axis=-1), logdet


LOSSES: dict[str, Callable] = {"nll": innovation_nll, "pose": pose_loss, "nees": nees_loss}
