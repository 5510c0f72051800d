"""SLAM filters and the driver that runs them."""

from . import _resampling as resampling  # noqa: F401 (public submodule)
from ._association import (
    ASSOCIATIONS as ASSOCIATIONS,
    DISCARDED as DISCARDED,
    DROPPED as DROPPED,
    INVALID as INVALID,
    JCBB as JCBB,
    NEW as NEW,
    AbstractAssociation as AbstractAssociation,
    Known as Known,
    NearestNeighbour as NearestNeighbour,
    compact_ids as compact_ids,
    dense_ids as dense_ids,
    expected_association as expected_association,
    individual_compatibility as individual_compatibility,
    mixture_loglik as mixture_loglik,
    nearest_neighbour as nearest_neighbour,
    original_ids as original_ids,
)
from ._base import RUN_AXIS as RUN_AXIS, AbstractFilter as AbstractFilter
from ._driver import (
    SaveAt as SaveAt,
    Trace as Trace,
    default_checkpoint as default_checkpoint,
    run_filter as run_filter,
)
from ._ekf import EKFSLAM as EKFSLAM, EKFInfo as EKFInfo, EKFState as EKFState
from ._fastslam import (
    FastSLAM as FastSLAM,
    FastSLAMInfo as FastSLAMInfo,
    FastSLAMState as FastSLAMState,
)
from ._linearization import (
    FEJ as FEJ,
    LINEARIZATIONS as LINEARIZATIONS,
    AbstractLinearization as AbstractLinearization,
    Ideal as Ideal,
    IdealTruth as IdealTruth,
    Linearization as Linearization,
    Standard as Standard,
)
from ._pose import (
    propagate_pose as propagate_pose,
    propagate_poses as propagate_poses,
    step_estimates as step_estimates,
)
from ._proposal import (
    PROPOSALS as PROPOSALS,
    AbstractProposal as AbstractProposal,
    MotionProposal as MotionProposal,
    OptimalProposal as OptimalProposal,
)
from ._registry import (
    FILTERS as FILTERS,
    FilterSpec as FilterSpec,
    filter_names as filter_names,
    make_filter as make_filter,
    register_filter as register_filter,
    resampler_names as resampler_names,
)
from ._resampling import RESAMPLERS as RESAMPLERS, register_resampler as register_resampler
