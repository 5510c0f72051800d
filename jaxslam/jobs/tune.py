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

from .. import metrics, plot
from .._io import write_json
from .._version import __version__
from .._xla import filter_jit
from ..filters import EKFSLAM
from ..models import NoiseParams
from ..sim import Measurements, Scenario, SimData
from ..tuning import (
    FitResult,
    ModelParams,
    as_batch,
    batch_traces,
    consistency,
    fit,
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


def tune_log(
    log_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    seconds: float | None = None,
    association: str = "nn",
    capacity: int | None = None,
    fit_steering_bias: bool = False,
    fit_noise: str = "all",
    config: str | os.PathLike | None = None,
    solver: str = "bfgs",
    max_steps: int = 30,
    progress=None,
) -> dict[str, Any]:
    """Fit a log's noise sigmas (and optionally a steering bias) by maximising EKF-SLAM's
    innovation likelihood on the log, from the log's own values, and write them in the
    ``log.json`` form.

    The fit runs on the first `seconds` of the log (default: all of it; reverse mode over a
    long log costs a few forward passes per solver step, see `jaxslam.tuning.fit`). With
    nearest-neighbour association the set of accepted observations depends on the noise, so the
    likelihood is not that of fixed data and favours larger noise somewhat (see
    `jaxslam.tuning.innovation_nll`); with ids in the log use ``association="known"``.

    `fit_noise`: which sigmas are fitted, ``"all"``, ``"control"`` or ``"observation"`` (the
    others are held at the log's values). `config`: start from this ``log.json`` instead of the
    log's own (e.g. to continue an earlier fit).

    Writes, atomically, ``out_dir/log.json`` (the log's ``log.json`` with the fitted noise,
    and the steering bias in ``meta.fitted_steering_bias`` if fitted: replay with it by
    copying it over the log's, or ``jaxslam replay LOGDIR --config out_dir/log.json``) and
    ``out_dir/tune.json`` (initial and fitted sigmas, loss history, iterations, seconds, NIS per
    degree of freedom before and after on the fitted segment). Returns the ``tune.json``
    object.
    """
    import jax

    from .. import filters as F
    from .replay import ReplayOptions, _setup

    _check_solver("tune_log", solver)
    if association not in ("known", "nn"):
        raise ValueError(f"tune_log: association must be 'known' or 'nn', got {association!r}")
    if seconds is not None and not seconds > 0:
        raise ValueError(f"tune_log: seconds must be > 0, got {seconds}")
    groups = {"all": (True, True), "control": (True, False), "observation": (False, True)}
    if fit_noise not in groups:
        raise ValueError(f"tune_log: fit_noise must be one of {sorted(groups)}, got {fit_noise!r}")
    from ..data import read_log, read_log_config

    log = read_log(log_dir)
    if config is not None:
        log = dataclasses.replace(log, config=read_log_config(config))
    # no leading blocks: a while_loop has no reverse mode
    options = ReplayOptions(association=association, capacity=capacity, blocks=0)
    log, filt, params, ep, _, pose0, cov0, st = _setup(log, options)
    t = np.asarray(ep.t)
    K = len(t) if seconds is None else int(np.searchsorted(t, t[0] + seconds, side="right"))
    if K < 2:
        raise ValueError(f"tune_log: the first {seconds} s of the log hold fewer than 2 scans")
    meas = jax.tree.map(lambda a: a[:K], ep.measurements)
    init = ModelParams.from_filter(filt, params)
    fit_c, fit_o = groups[fit_noise]
    spec = tune_spec(init, control_noise=fit_c, obs_noise=fit_o, steering_bias=fit_steering_bias)
    res = fit(
        filt,
        init,
        meas,
        loss="nll",
        tune=spec,
        solver=SOLVERS[solver](),
        max_steps=max_steps,
        init_pose=pose0,
        init_cov=cov0,
        progress=progress,
    )
    cfg = log.config
    fitted_noise = res.params.noise
    new_cfg = cfg.replace(
        control_std=tuple(float(v) for v in np.asarray(fitted_noise.control_std)),
        obs_std=tuple(float(v) for v in np.asarray(fitted_noise.obs_std)),
    )
    if fit_steering_bias:
        meta = dict(new_cfg.meta)
        meta["fitted_steering_bias"] = float(res.params.steering_bias)
        new_cfg = new_cfg.replace(meta=meta)

    def nis_per_dof(q):
        f, noise = q.apply(filt)
        tr = jax.jit(
            lambda m: F.run_filter(f, noise, m, init_pose=pose0, init_cov=cov0, throw=False)
        )(meas)
        nis, upd = np.asarray(tr.info.nis), np.asarray(tr.info.assoc) >= 0
        return float(nis[upd].sum() / (2 * max(int(upd.sum()), 1))), int(upd.sum())

    before, n_before = nis_per_dof(init)
    after, n_after = nis_per_dof(res.params)
    std = lambda n: {  # noqa: E731
        "control": dict(zip(cfg.control_columns, np.asarray(n.control_std).tolist())),
        "nominal_dt": cfg.nominal_dt,
        "observation": dict(zip(("range", "bearing"), np.asarray(n.obs_std).tolist())),
    }
    out = {
        "jaxslam_version": __version__,
        "command": "tune",
        "log": os.path.abspath(os.fspath(log_dir)),
        "association": association,
        "fit_noise": fit_noise,
        "capacity": st["capacity"],
        "epochs": K,
        "log_seconds": float(t[K - 1] - t[0]),
        "solver": solver,
        "initial": {"noise_std": std(init.noise)},
        "fitted": {
            "noise_std": std(fitted_noise),
            **({"steering_bias": float(res.params.steering_bias)} if fit_steering_bias else {}),
        },
        **fit_report(res),
        "nis_per_dof_before": before,
        "nis_per_dof_after": after,
        "updates_before": n_before,
        "updates_after": n_after,
    }
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "log.json"), new_cfg.to_dict())
    write_json(os.path.join(out_dir, "tune.json"), out)
    return out
