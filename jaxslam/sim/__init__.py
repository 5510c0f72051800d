"""The reference simulator."""

from ._scenario import DEFAULTS as DEFAULTS, Scenario as Scenario
from ._simulate import (
    Measurements as Measurements,
    SimData as SimData,
    Truth as Truth,
    simulate as simulate,
    simulate_epoch as simulate_epoch,
)
