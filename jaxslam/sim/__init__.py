"""The reference simulator."""

from .._measurements import Measurements as Measurements
from ._scenario import DEFAULTS as DEFAULTS, Scenario as Scenario
from ._simulate import (
    SimData as SimData,
    Truth as Truth,
    simulate as simulate,
    simulate_epoch as simulate_epoch,
)
from ._twin import Twin as Twin
