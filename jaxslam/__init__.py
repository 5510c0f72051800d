"""jaxslam: JAX-accelerated, differentiable probabilistic landmark SLAM.

The library never changes JAX's configuration: enable float64 yourself
(``jax.config.update("jax_enable_x64", True)``), as the CLI, tests and experiments do.
"""

import importlib as _importlib

from . import (
    data as data,
    evaluation as evaluation,
    filters as filters,
    io as io,
    metrics as metrics,
    models as models,
    scenarios as scenarios,
    sim as sim,
    tuning as tuning,
)
from ._misc import wrap_angle as wrap_angle
from ._solution import RESULTS as RESULTS
from ._version import __version__ as __version__
from ._xla import filter_compiler_options as filter_compiler_options
from .filters import (
    DISCARDED as DISCARDED,
    DROPPED as DROPPED,
    EKFSLAM as EKFSLAM,
    INVALID as INVALID,
    NEW as NEW,
    RUN_AXIS as RUN_AXIS,
    AbstractFilter as AbstractFilter,
    EKFInfo as EKFInfo,
    EKFState as EKFState,
    FastSLAM as FastSLAM,
    FastSLAMInfo as FastSLAMInfo,
    FastSLAMState as FastSLAMState,
    IdealTruth as IdealTruth,
    SaveAt as SaveAt,
    Trace as Trace,
    make_filter as make_filter,
    run_filter as run_filter,
)
from .models import (
    AbstractMotionModel as AbstractMotionModel,
    AbstractObservationModel as AbstractObservationModel,
    AcfrUte as AcfrUte,
    Bicycle as Bicycle,
    NoiseParams as NoiseParams,
    RangeBearing as RangeBearing,
    RangeBias as RangeBias,
    SpeedCalibration as SpeedCalibration,
    SteeringBias as SteeringBias,
    Unicycle as Unicycle,
)
from .montecarlo import MonteCarloResult as MonteCarloResult, montecarlo as montecarlo
from .sim import (
    Measurements as Measurements,
    Scenario as Scenario,
    SimData as SimData,
    Truth as Truth,
    simulate as simulate,
)
from .tuning import (
    FitResult as FitResult,
    ModelParams as ModelParams,
    fit as fit,
    innovation_nll as innovation_nll,
)

# The jobs (file-writing studies behind the CLI), the benchmarks, the plots and the CLI load on
# first use: importing jaxslam does not import matplotlib or the application layer.
_LAZY = ("bench", "cli", "jobs", "plot")


def __getattr__(name: str):
    if name in _LAZY:
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(
    n for n in globals() if not n.startswith("_") and n not in ("annotations",)
) + list(_LAZY)
