"""The jobs: read the inputs, run a study, write its files, return its summary.

Each `jaxslam` subcommand is a thin argument parser over one of these, and a script can call
them the same way:

- `jaxslam.jobs.montecarlo.montecarlo_job`: a Monte Carlo study to ``summary.json``,
  ``results.npz``, ``nees.png``, ``map.png``;
- `jaxslam.jobs.simulate`: one simulated run to an ``.npz`` and, optionally, a log folder;
  `filter_job`: a filter over an ``.npz`` of measurements;
- `jaxslam.jobs.replay`: a log replayed with a filter (`replay`, `replay_job`), and the Victoria
  Park conversion;
- `jaxslam.jobs.tune`: fitting noise and model parameters on simulated runs (`tune_job`) or
  on a log (`tune_log`);
- `jaxslam.jobs.bench`: the benchmark tables.

The library below (filters, studies, metrics) never imports this package.
"""

import importlib as _importlib

_JOBS = ("bench", "montecarlo", "replay", "simulate", "tune")


def __getattr__(name: str):  # `jaxslam.jobs.replay` after `import jaxslam`, loaded on first use
    if name in _JOBS:
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
