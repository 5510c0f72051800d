"""The built-in names the command line offers as choices, in a leaf module that imports nothing:
``jaxslam --help`` and an argument error answer before JAX loads.

The registries hold the same names (`jaxslam.filters.FILTERS`, `jaxslam.filters.RESAMPLERS`,
`jaxslam.filters.ASSOCIATIONS`, `jaxslam.jobs.tune.SOLVERS`); tests/test_registry.py checks
that they agree. A filter or resampler a program registers itself is not a CLI choice (the CLI
runs no user code)."""

FILTERS = ("ekf", "iekf", "ekf-fej", "ekf-ideal", "fastslam1", "fastslam2")
SIMULATION_ONLY_FILTERS = ("ekf-ideal",)  # needs the simulation's truth
LOG_FILTERS = tuple(n for n in FILTERS if n not in SIMULATION_ONLY_FILTERS)
RESAMPLERS = ("systematic", "stratified", "multinomial", "residual")
ASSOCIATIONS = ("known", "nn", "jcbb")
UPDATES = ("batch", "sequential")  # EKFSLAM's update_mode
SOLVERS = ("bfgs", "lm")
LOG_LOSSES = ("nll", "ate", "nees")
