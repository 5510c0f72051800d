"""Motion and observation models and their noise."""

from ._acfr import AcfrUte as AcfrUte, WhiteControlNoise as WhiteControlNoise
from ._base import (
    AbstractMotionModel as AbstractMotionModel,
    AbstractObservationModel as AbstractObservationModel,
)
from ._bicycle import Bicycle as Bicycle
from ._noise import NoiseParams as NoiseParams
from ._range_bearing import RangeBearing as RangeBearing
from ._unicycle import Unicycle as Unicycle
