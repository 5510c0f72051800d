"""The main job: a Monte Carlo study written to a folder."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

from .. import plot
from .._io import write_json, write_npz
from .._version import __version__
from ..montecarlo import MonteCarloResult, montecarlo


def montecarlo_job(
    out: str | os.PathLike,
    filt,
    params,
    scenario,
    *,
    runs: int,
    seed: int,
    describe: dict[str, Any] | None = None,
    chunk_size: int | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    extra: dict[str, Any] | None = None,
) -> tuple[dict[str, Any] | None, MonteCarloResult]:
    """Run `runs` simulations of `scenario` through `filt` (`jaxslam.montecarlo`, finished
    chunks kept in `checkpoint`, default ``OUT/chunks``) and write, on process 0 of a
    multi-host study, ``summary.json`` (the settings in `describe`, the scenario, the filter
    noise and `MonteCarloResult.summary`), ``results.npz`` (the per-epoch series, ``run_*``
    per-run metrics and ``example_*`` run 0), ``nees.png`` and ``map.png``; `extra` entries
    go into the summary after the results (e.g. a twin's real log).

    **Returns:** ``(summary, result)``; the summary is ``None`` on the other processes."""
    import jax
    import jax.random as jr

    checkpoint = checkpoint if checkpoint is not None else os.path.join(out, "chunks")
    res = montecarlo(
        filt,
        params,
        scenario,
        runs=runs,
        key=jr.key(seed),
        chunk_size=chunk_size,
        progress=progress,
        checkpoint_dir=checkpoint,
        resume=resume,
        overwrite=overwrite,
    )
    if jax.process_index() != 0:  # process 0 writes the outputs
        return None, res
    describe = dict(describe or {})
    summary = {
        "jaxslam_version": __version__,
        "command": "montecarlo",
        **describe,
        "seed": seed,
        "dtype": str(np.asarray(params.control_std).dtype),
        "scenario": scenario.config,
        "processes": jax.process_count(),
        "filter_noise_std": {
            "control": np.asarray(params.control_std).tolist(),
            "obs": np.asarray(params.obs_std).tolist(),
        },
        **res.summary(),
        **(extra or {}),
    }
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "summary.json"), summary)
    ex = res.example
    write_npz(
        os.path.join(out, "results.npz"),
        times=res.times,
        anees_pose=res.anees_pose,
        anees_position=res.anees_position,
        nees_band=np.asarray(res.band(3)),
        rmse_position=res.rmse_position,
        rmse_heading=res.rmse_heading,
        **{f"run_{k}": np.asarray(v) for k, v in res.per_run.items()},
        **{f"example_{k}": np.asarray(v) for k, v in ex.items()},
    )
    label = ", ".join(str(describe[k]) for k in ("filter", "association") if k in describe)
    plot.nees(
        res.times,
        res.anees_pose,
        res.band(3),
        os.path.join(out, "nees.png"),
        title=f"Average pose NEES, {res.good_runs} runs" + (f" ({label})" if label else ""),
    )
    plot.slam_map(
        os.path.join(out, "map.png"),
        true_landmarks=np.asarray(scenario.landmarks),
        est_means=ex["map_mean"],
        est_covs=ex["map_cov"],
        est_active=ex["map_active"],
        true_path=ex["truth"],
        est_path=ex["pose"],
        title="Run 0: true and estimated map and path",
    )
    return summary, res
