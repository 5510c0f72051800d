"""One simulated run to files, and a filter over such a file."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .._io import write_npz
from ..data._npz import load_measurements_npz, write_simulation_npz


def simulate_job(
    out: str | os.PathLike, scenario, *, seed: int = 0, log: str | os.PathLike | None = None
):
    """Simulate one run of `scenario` (`jaxslam.simulate` with ``jr.key(seed)``) and write it
    as the ``.npz`` `out` (`jaxslam.data.write_simulation_npz`) and, with `log`, as a log
    folder that `jaxslam replay` reads (checked with `jaxslam.data.validate_log`).

    **Returns:** the `jaxslam.SimData`."""
    import jax.random as jr

    from ..sim import simulate

    d = simulate(jr.key(seed), scenario)
    write_simulation_npz(out, scenario, d)
    if log is not None:
        from ..data import simulation_log, validate_log, write_log

        write_log(log, simulation_log(scenario, d))
        validate_log(log)
    return d


def default_capacity(meas, num_landmarks: int, association: str) -> int:
    """The landmark slots for a filter over `meas` when none is given: `num_landmarks` (the
    scenario's) or the largest id + 1; with nearest-neighbour association (which may map
    spurious landmarks) at least 8 per observation slot used and 64."""
    cap = int(max(num_landmarks, np.asarray(meas.ids).max(initial=-1) + 1, 1))
    if association == "nn":
        cap = max(cap, int(np.asarray(meas.valid).sum(axis=1).max(initial=0)) * 8, 64)
    return cap


def filter_job(
    data: str | os.PathLike,
    out: str | os.PathLike,
    make_filter,
    params,
    *,
    association: str,
    capacity: int | None = None,
    num_landmarks: int = 0,
    seed: int = 0,
) -> tuple[Any, dict[str, Any]]:
    """Run a filter over the measurements ``.npz`` `data` and write ``out`` (an ``.npz``:
    ``t``, ``pose`` (K, 3), ``pose_cov``, ``nis``, ``assoc``, ``loglik``, and the map
    ``map_mean``, ``map_cov``, ``map_active``, ``map_ids``, the data's own ids).

    `make_filter(capacity)` builds the filter; the capacity is `capacity` or
    `default_capacity` (with `num_landmarks`, the scenario's). With ``association="known"`` every valid observation needs an id >= 0;
    sparse ids go to dense slots (`jaxslam.filters.compact_ids`).

    **Returns:** ``(trace, {"epochs", "landmarks", "result"})``, ``result`` a `RESULTS` code."""
    import jax.random as jr

    from ..filters import dense_ids, original_ids, run_filter

    meas, f = load_measurements_npz(data)
    id_table = None
    if association == "known":
        if not (np.asarray(meas.ids)[np.asarray(meas.valid)] >= 0).all():
            raise ValueError("--association known needs `ids` >= 0 for every valid observation")
        meas, id_table = dense_ids(meas)  # slot = id: ids with holes to dense slots
    if capacity is None:
        capacity = default_capacity(meas, num_landmarks, association)
    filt = make_filter(capacity)
    pose0 = np.asarray(f["start_pose"], dtype=float) if "start_pose" in f else np.zeros(3)
    key = jr.key(seed) if filt.needs_key else None
    tr = run_filter(filt, params, meas, init_pose=pose0, key=key, throw=False)
    means, covs, active, ids = filt.map_estimate(tr.final_state)
    ids = original_ids(ids, id_table)  # the data's own ids
    write_npz(
        out,
        t=np.asarray(f["t"]) if "t" in f else np.arange(1, meas.num_epochs + 1, dtype=float),
        pose=np.asarray(tr.pose),
        pose_cov=np.asarray(tr.pose_cov),
        nis=np.asarray(tr.info.nis),
        assoc=np.asarray(tr.info.assoc),
        loglik=np.asarray(tr.info.loglik),
        map_mean=np.asarray(means),
        map_cov=np.asarray(covs),
        map_active=np.asarray(active),
        map_ids=np.asarray(ids),
    )
    info = {
        "epochs": meas.num_epochs,
        "landmarks": int(np.asarray(active).sum()),
        "result": int(tr.result._value),
    }
    return tr, info
