"""jaxslam: JAX-accelerated, differentiable probabilistic landmark SLAM.

The library never changes JAX's configuration: enable float64 yourself
(``jax.config.update("jax_enable_x64", True)``), as the CLI, tests and experiments do.
"""

from . import (
    bench as bench,
    data as data,
    evaluation as evaluation,
    filters as filters,
    io as io,
    metrics as metrics,
    models as models,
    replay as replay,
    scenarios as scenarios,
    sim as sim,
    tuning as tuning,
)
from ._misc import wrap_angle as wrap_angle
from ._solution import RESULTS as RESULTS
from ._xla import filter_compiler_options as filter_compiler_options
from .filters import (
    EKFSLAM as EKFSLAM,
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
    run_filter as run_filter,
)
from .models import (
    AbstractMotionModel as AbstractMotionModel,
    AbstractObservationModel as AbstractObservationModel,
    AcfrUte as AcfrUte,
    Bicycle as Bicycle,
    NoiseParams as NoiseParams,
    RangeBearing as RangeBearing,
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
    RangeBias as RangeBias,
    SteeringBias as SteeringBias,
    fit as fit,
    innovation_nll as innovation_nll,
)

__version__ = "0.1.0"
