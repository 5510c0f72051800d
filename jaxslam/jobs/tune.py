"""Fitting a filter's noise and model parameters: on simulated runs (`tune_job`, the
``jaxslam tune`` job) and on a log (`tune_log`, ``jaxslam tune LOG``)."""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import optimistix as optx

from .. import _names, metrics, plot
from .._io import write_json
from .._version import __version__
from .._xla import filter_jit
from ..data._log_config import UNCALIBRATED
from ..filters import EKFSLAM, default_checkpoint, run_filter
from ..models import NoiseParams
from ..sim import Measurements, Scenario, SimData
from ..tuning import (
    FitResult,
    GroundTruthFixes,
    ModelParams,
    as_batch,
    ate_loss,
    batch_traces,
    consistency,
    fit,
    innovation_nll,
    position_nees_loss,
    simulate_runs,
    tune_spec,
)

SOLVERS: dict[str, Callable[[], optx.AbstractMinimiser | optx.AbstractLeastSquaresSolver]] = {
    "bfgs": lambda: optx.BFGS(rtol=1e-6, atol=1e-6),
    "lm": lambda: optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6),  # on whitened innovations
}
"""The solvers the tuning jobs offer by name."""


def _check_solver(who: str, solver: str) -> None:
    if solver not in SOLVERS:
        raise ValueError(f"{who}: solver must be one of {sorted(SOLVERS)}, got {solver!r}")


def fit_report(res: FitResult) -> dict[str, Any]:
    """The fit's part of ``tune.json``: the loss at the start and the end, its history, the
    solver's iterations, result and wall time."""
    return {
        "loss_initial": float(res.loss_history[0]),
        "loss_final": res.loss,
        "loss_history": [float(x) for x in res.loss_history],
        "iterations": res.num_steps,
        "result": res.message,
        "success": res.success,
        "fit_seconds": res.seconds,
    }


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
    progress: Callable[[Any], None] | None = None,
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
    landmark slots (default: `EKFSLAM.from_scenario`'s); `progress`: called with a
    `jaxslam.tuning.FitStep` after every solver step.
    """
    if data is None and (int(runs) != runs or runs < 1):
        raise ValueError(f"tune_job: runs must be a positive integer, got {runs!r}")
    if not start_factor > 0:
        raise ValueError(f"tune_job: start_factor must be > 0, got {start_factor}")
    _check_solver("tune_job", solver)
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
    runs = int(as_batch(data)[0].controls.shape[0])
    res = fit(
        filt,
        init,
        data,
        loss=loss,
        tune=spec,
        solver=SOLVERS[solver](),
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
        **fit_report(res),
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
    write_json(os.path.join(out_dir, "tune.json"), out)
    K = as_batch(data)[0].controls.shape[1]
    times = scenario.epoch_times if K == scenario.num_epochs else np.arange(1, K + 1)
    plot.tuning(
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
    tr, _ = batch_traces(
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


HOLDOUT_ATE_TOLERANCE = 0.10
HOLDOUT_LANDMARK_TOLERANCE = 0.05
"""How much worse the fitted values may be on the held-out part before `tune_log` calls the fit
worse: 10 % more held-out ATE, or 5 % (and at least 2) more landmarks. One run's ATE moves by a
few per cent with any change of the noise (other associations, other linearisation points:
on a simulated log, the correct speed scale fitted on 60 s moved it by +3.5 %); what the check
guards against is a fit that breaks the replay (on Victoria Park, ATE x20-x50 and a full map)."""

LOG_LOSSES = _names.LOG_LOSSES
"""The losses `tune_log` fits: the likelihood of all observations, or (with ground truth)
the aligned trajectory error or the position NEES's consistency."""


def tune_log(
    log_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    seconds: float | None = None,
    holdout: bool = True,
    association: str = "nn",
    capacity: int | None = None,
    loss: str = "nll",
    fit_noise: str = "all",
    fit_steering_bias: bool = False,
    fit_speed_scale: bool = False,
    fit_speed_bias: bool = False,
    fit_range_bias: bool = False,
    groundtruth_std: float = 0.0,
    config: str | os.PathLike | None = None,
    solver: str = "bfgs",
    max_steps: int = 30,
    uncertainty: bool = True,
    progress: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Fit a log's noise sigmas (and optionally its calibration: speed scale and offset,
    steering bias, range bias) by EKF-SLAM on the first part of the log, check the fit on the
    part not fitted, and write the result in the ``log.json`` form.

    **The fit.** `loss` ``"nll"``: maximise the likelihood of all the observations
    (`jaxslam.tuning.innovation_nll`: under nearest neighbour every observation enters, the
    ones no landmark explains with the new-landmark density); ``"ate"``: minimise the
    trajectory error against the log's ground truth after an SE(2) alignment
    (`jaxslam.tuning.ate_loss`, a calibration: reuse the noise on runs without ground truth);
    ``"nees"``: make the position NEES against the ground truth consistent, by the log score of
    the fixes under the filter's estimate (`jaxslam.tuning.position_nees_loss`;
    `groundtruth_std`: the fixes' own standard deviation in m, added to the filter's
    covariance).
    It starts from the log's own values (or `config`'s) and runs on the first `seconds` of
    the log (default: the first half with `holdout`, else all of it).

    **The check** (`holdout`, default on): the start and the fitted values are each replayed
    over the whole log as ``jaxslam replay`` does (the association, the log's gates and
    capacity, not the fit's `capacity`), and evaluated on the part not fitted: the ATE against the ground truth there
    (aligned on those fixes; with ground truth), the landmarks mapped, the replay's result
    (capacity) and the NIS per degree of freedom of the updates there. The fit is ``"worse"``
    where the fitted values give a held-out ATE more than 10 % higher, more landmarks (by 5 %,
    and at least 2), or a failed replay where the start's
    succeeded (`HOLDOUT_ATE_TOLERANCE`, `HOLDOUT_LANDMARK_TOLERANCE`); `tune.json` records
    both evaluations and the ``verdict``.

    **The uncertainty** (`uncertainty`): the standard errors of the fitted values from the
    inverse Hessian of the negative log-likelihood at the optimum (central differences of its
    gradient; ``"nll"`` only), in the units of `tune.json`.

    Writes, atomically, ``out_dir/log.json`` (the log's ``log.json`` with the fitted noise and
    calibration: ``jaxslam replay LOGDIR --config out_dir/log.json``) and
    ``out_dir/tune.json``. Returns the ``tune.json`` object. `progress`: called with a
    `jaxslam.tuning.FitStep` after every solver step.
    """
    import jax

    from ..data import read_log, read_log_config
    from .replay import ReplayOptions, _setup

    _check_solver("tune_log", solver)
    if association not in _names.ASSOCIATIONS:
        raise ValueError(
            f"tune_log: association must be 'known', 'nn' or 'jcbb', got {association!r}"
        )
    if loss not in LOG_LOSSES:
        raise ValueError(f"tune_log: loss must be one of {LOG_LOSSES}, got {loss!r}")
    if seconds is not None and not seconds > 0:
        raise ValueError(f"tune_log: seconds must be > 0, got {seconds}")
    groups = {"all": (True, True), "control": (True, False), "observation": (False, True)}
    if fit_noise not in groups:
        raise ValueError(f"tune_log: fit_noise must be one of {sorted(groups)}, got {fit_noise!r}")
    if int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"tune_log: max_steps must be a positive integer, got {max_steps!r}")
    t_start = time.perf_counter()
    log = read_log(log_dir)
    if config is not None:
        log = dataclasses.replace(log, config=read_log_config(config))
    if loss in ("ate", "nees") and log.groundtruth is None:
        raise ValueError(
            f"tune_log: loss {loss!r} needs ground truth: {log.folder or 'the log'} has no "
            "groundtruth.csv"
        )
    cfg = log.config
    # The filter to fit runs the log's models without its calibration: the fitted
    # `ModelParams` carry the whole calibration, starting from the log's.
    base = dataclasses.replace(log, config=cfg.replace(**UNCALIBRATED))
    options = ReplayOptions(association=association, capacity=capacity, blocks=0)
    _, filt, noise, ep, _, pose0, cov0, st = _setup(base, options)
    t = np.asarray(ep.t)
    span = float(t[-1] - t[0])
    window = seconds if seconds is not None else (span / 2 if holdout else None)
    K = len(t) if window is None else int(np.searchsorted(t, t[0] + window, side="right"))
    if K < 2:
        raise ValueError(f"tune_log: the first {window} s of the log hold fewer than 2 scans")
    if holdout and K >= len(t):
        raise ValueError(
            f"tune_log: the fit window ({window} s) covers the whole log ({span:.1f} s): "
            "nothing is left to check it on; fit on less (seconds) or pass holdout=False"
        )
    meas = jax.tree.map(lambda a: a[:K], ep.measurements)
    init = ModelParams(
        noise,
        None,
        steering_bias=cfg.steering_bias,
        range_bias=cfg.range_bias,
        speed_scale=cfg.speed_scale,
        speed_bias=cfg.speed_bias,
    )
    fit_c, fit_o = groups[fit_noise]
    spec = tune_spec(
        init,
        control_noise=fit_c,
        obs_noise=fit_o,
        steering_bias=fit_steering_bias,
        range_bias=fit_range_bias,
        speed_scale=fit_speed_scale,
        speed_bias=fit_speed_bias,
    )
    if loss in ("ate", "nees"):
        fixes = GroundTruthFixes.at_epochs(t[:K], log.groundtruth_t, log.groundtruth)
        kw = dict(init_pose=pose0, init_cov=cov0, checkpoint_every=default_checkpoint(K))
        if loss == "nees":
            kw["groundtruth_std"] = float(groundtruth_std)
        supervised = ate_loss if loss == "ate" else position_nees_loss
        # BFGS's first step is minus the gradient: the loss must be of order one (`fit`), so
        # it is divided by its magnitude at the start.
        start = float(
            filter_jit(lambda f, p, d: supervised(f, p, d, fixes, **kw))(filt, init, meas)
        )
        if not math.isfinite(start):
            raise ValueError(
                f"tune_log: the {loss} loss at the start is {start}: the filter fails on the "
                "fit window with the start values (try replay on it)"
            )
        loss_scale = abs(start) if abs(start) > 1e-12 else 1.0

        def objective(f, p, d):
            return supervised(f, p, d, fixes, **kw) / loss_scale

        fit_loss = objective
    else:
        fixes, fit_loss, loss_scale = None, "nll", None
    res = fit(
        filt,
        init,
        meas,
        loss=fit_loss,
        tune=spec,
        solver=SOLVERS[solver](),
        max_steps=max_steps,
        init_pose=pose0,
        init_cov=cov0,
        progress=progress,
    )
    fitted = res.params
    new_cfg = cfg.replace(
        control_std=tuple(float(v) for v in np.asarray(fitted.noise.control_std)),
        obs_std=tuple(float(v) for v in np.asarray(fitted.noise.obs_std)),
        **{k: float(getattr(fitted, k)) for k in UNCALIBRATED},
    )
    tuned = {
        "control_noise": fit_c,
        "observation_noise": fit_o,
        "steering_bias": bool(fit_steering_bias),
        "speed_scale": bool(fit_speed_scale),
        "speed_bias": bool(fit_speed_bias),
        "range_bias": bool(fit_range_bias),
    }
    out: dict[str, Any] = {
        "jaxslam_version": __version__,
        "command": "tune",
        "log": os.path.abspath(os.fspath(log_dir)),
        "association": association,
        "loss": loss,
        "loss_definition": _LOSS_DEFINITIONS[loss]
        + (
            "; the fit minimises it divided by its magnitude at the start (loss_scale), and the "
            "loss history is in those units"
            if loss_scale is not None
            else ""
        ),
        **({"groundtruth_std": float(groundtruth_std)} if loss == "nees" else {}),
        **({"loss_scale": loss_scale} if loss_scale is not None else {}),
        "tuned": tuned,
        "capacity": st["capacity"],
        "gate_accept": st["gate_accept"],
        "gate_new": st["gate_new"],
        "fit_epochs": K,
        "fit_noise": fit_noise,
        "fit_seconds_of_log": float(t[K - 1] - t[0]),
        "log_seconds": span,
        "solver": solver,
        "initial": _log_values(cfg),
        "fitted": _log_values(new_cfg),
        **fit_report(res),
    }
    if uncertainty and loss == "nll":
        out["standard_error"] = _standard_errors(filt, res, meas, spec, pose0, cov0)
    out["nis_per_dof_fit_window"] = {
        "initial": _nis_per_dof_log(filt, init, meas, pose0, cov0),
        "fitted": _nis_per_dof_log(filt, fitted, meas, pose0, cov0),
    }
    if holdout:
        split = float(t[K - 1])
        evals = {
            name: _heldout_evaluation(log, c, association, split)
            for name, c in (("initial", cfg), ("fitted", new_cfg))
        }
        verdict, reasons = _verdict(evals["initial"], evals["fitted"])
        out["holdout"] = {
            "definition": (
                "each parameter set replayed over the whole log as `jaxslam replay` does "
                f"(association {association!r}, the log's gates and capacity); ATE: RMS "
                "position error at the ground-truth fixes after the fit window, after an SE(2) "
                "alignment on those fixes; landmarks: mapped over the whole replay; NIS per "
                "dof: over the updates after the fit window. worse: held-out ATE more than "
                f"{HOLDOUT_ATE_TOLERANCE:.0%} higher, more landmarks (by "
                f"{HOLDOUT_LANDMARK_TOLERANCE:.0%} and at least 2), or a failed replay where "
                "the start's succeeded"
            ),
            "split_time": split,
            **evals,
            "verdict": verdict,
            "reasons": reasons,
        }
    out["seconds"] = time.perf_counter() - t_start
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "log.json"), new_cfg.to_dict())
    write_json(os.path.join(out_dir, "tune.json"), out)
    return out


_LOSS_DEFINITIONS = {
    "nll": (
        "negative log-likelihood of all valid observations of the fit window: the joint "
        "innovation density of the updates, and for every observation not updated the mixture "
        "of every mapped landmark's density and the new-landmark density 1/footprint; a gated "
        "association evaluated with its accept gate widened to the chi-square 99.9 % quantile"
    ),
    "ate": (
        "mean squared position error at the ground-truth fixes of the fit window (estimate "
        "interpolated linearly between epochs) after a least-squares SE(2) alignment"
    ),
    "nees": (
        "negative log-likelihood per fix of the fit window's ground-truth fixes under the "
        "filter's position estimate (NEES/2 + log det S/2 + log 2 pi, after the SE(2) "
        "alignment of 'ate'; S the filter's position covariance, rotated by the alignment, "
        "plus the fixes' own variance groundtruth_std^2): its minimum makes the NEES consistent"
    ),
}


def _log_values(cfg) -> dict[str, Any]:
    """A config's tunable values in `tune.json`'s form (natural units: m/s, rad, m)."""
    return {
        "noise_std": {
            "control": dict(zip(cfg.control_columns, map(float, cfg.control_std))),
            "nominal_dt": cfg.nominal_dt,
            "observation": dict(zip(("range", "bearing"), map(float, cfg.obs_std))),
        },
        "calibration": cfg.calibration,
    }


@filter_jit
def _nis_log_sums(filt, params, meas, init_pose, init_cov):
    f, noise = params.apply(filt)
    tr = run_filter(f, noise, meas, init_pose=init_pose, init_cov=init_cov, throw=False)
    upd = tr.info.assoc >= 0
    return jnp.sum(jnp.where(upd, tr.info.nis, 0.0)), jnp.sum(upd)


def _nis_per_dof_log(filt, params, meas, init_pose, init_cov) -> dict[str, Any]:
    tot, n = _nis_log_sums(filt, params, meas, init_pose, init_cov)
    n = int(n)
    return {"nis_per_dof": float(tot) / (2 * n) if n else None, "updates": n}


def _standard_errors(filt, res, meas, spec, pose0, cov0) -> dict[str, Any]:
    """Standard errors of the tuned leaves from the inverse Hessian of the total negative
    log-likelihood at the optimum, in `tune.json`'s units (a sigma's from its log's by the
    delta method). The Hessian: central differences of the reverse-mode gradient (2 n
    gradients for n values; forward-over-forward autodiff costs n^2 passes)."""
    import equinox as eqx
    import jax
    from jax.flatten_util import ravel_pytree

    y, frozen = eqx.partition(res.params, spec)
    flat, unravel = ravel_pytree(y)

    def nll(x):
        p = eqx.combine(unravel(x), frozen)
        return innovation_nll(filt, p, meas, init_pose=pose0, init_cov=cov0)

    grad = filter_jit(jax.grad(nll))
    x0 = np.asarray(flat)
    h = 1e-4 * np.maximum(1.0, np.abs(x0))
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = h[i]
        gp, gm = np.asarray(grad(jnp.asarray(x0 + e))), np.asarray(grad(jnp.asarray(x0 - e)))
        cols.append((gp - gm) / (2 * h[i]))
    hess = np.stack(cols, axis=1)
    hess = 0.5 * (hess + hess.T)
    ok = bool(np.all(np.isfinite(hess)) and np.all(np.linalg.eigvalsh(hess) > 0))
    cov = np.linalg.pinv(hess) if np.all(np.isfinite(hess)) else np.full_like(hess, np.nan)
    se = unravel(jnp.asarray(np.sqrt(np.abs(np.diag(cov)))))
    p = res.params
    out: dict[str, Any] = {
        "definition": (
            "sqrt of the diagonal of the inverse Hessian of the negative log-likelihood of the "
            "fit window at the optimum (central differences of its gradient; sigmas: delta "
            "method from their logs)"
        ),
        "hessian_positive_definite": ok,
    }
    noise_se = se.noise
    if noise_se.log_control_std is not None:
        out["control"] = (
            np.asarray(noise_se.log_control_std) * np.asarray(p.noise.control_std)
        ).tolist()
    if noise_se.log_obs_std is not None:
        out["observation"] = (
            np.asarray(noise_se.log_obs_std) * np.asarray(p.noise.obs_std)
        ).tolist()
    for k in UNCALIBRATED:
        v = getattr(se, k)
        if v is not None:
            out[k] = float(v)
    return out


def _heldout_evaluation(log, cfg, association, split) -> dict[str, Any]:
    """Replay the whole log with `cfg` (as ``jaxslam replay``) and evaluate the part after
    `split` (s): ATE there (SE(2)-aligned on those fixes), whole-run ATE, landmarks, result,
    NIS per dof after `split`."""
    from ..evaluation import evaluate, short_summary
    from .replay import replay

    res = replay(dataclasses.replace(log, config=cfg), association=association)
    after = res.t > split
    upd = (res.assoc >= 0) & after[:, None]
    n = int(upd.sum())
    out: dict[str, Any] = {
        "result": res.result,
        "landmarks": int(res.map_active.sum()),
        "landmarks_dropped": res.dropped_landmarks,
        "heldout_updates": n,
        "heldout_nis_per_dof": float(res.nis[upd].sum() / (2 * n)) if n else None,
        "replay_seconds": res.seconds,
    }
    if log.groundtruth is not None:
        motion, noise = cfg.motion_model(), cfg.noise()
        whole = evaluate(
            res.estimates,
            motion=motion,
            params=noise,
            groundtruth_t=log.groundtruth_t,
            groundtruth=log.groundtruth,
        )
        out["ate_whole_run"] = short_summary(whole.report)["ate_vs_groundtruth"]
        held = log.groundtruth_t > split
        if held.sum() >= 3:
            ev = evaluate(
                res.estimates,
                motion=motion,
                params=noise,
                groundtruth_t=log.groundtruth_t[held],
                groundtruth=log.groundtruth[held],
            )
            a = ev.report["ate"]
            out["heldout_ate"] = a["rmse"] if a else None
            out["heldout_ate_pairs"] = a["pairs"] if a else 0
    return out


def _verdict(before: dict, after: dict) -> tuple[str, list[str]]:
    """``("not worse" | "worse", reasons)``: the rules of `tune_log`'s check."""
    reasons = []
    if after["result"] != "successful" and before["result"] == "successful":
        reasons.append(f"the replay with the fitted values failed: {after['result']}")
    la, lb = after["landmarks"], before["landmarks"]
    if la > lb * (1 + HOLDOUT_LANDMARK_TOLERANCE) and la >= lb + 2:
        reasons.append(f"it maps more landmarks: {la} against {lb}")
    a, b = after.get("heldout_ate"), before.get("heldout_ate")
    if a is not None and b is not None and a > b * (1 + HOLDOUT_ATE_TOLERANCE):
        reasons.append(f"its held-out ATE is higher: {a:.3f} m against {b:.3f} m")
    return ("worse" if reasons else "not worse"), reasons
