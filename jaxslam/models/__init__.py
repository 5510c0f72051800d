"""Motion and observation models and their noise.

A motion model a log can name (``log.json``'s ``motion.model``) registers itself in its own
module (`register_motion_model`); `motion_model_registry` lists them in the order of the imports
below, which is the order error messages name them in.
"""

from ._base import (
    AbstractMotionModel as AbstractMotionModel,
    AbstractObservationModel as AbstractObservationModel,
    LoggedMotionModel as LoggedMotionModel,
    motion_model_registry as motion_model_registry,
    register_motion_model as register_motion_model,
    unregister_motion_model as unregister_motion_model,
)
from ._bicycle import Bicycle as Bicycle
from ._unicycle import Unicycle as Unicycle

# isort: split
from ._acfr import AcfrUte as AcfrUte, WhiteControlNoise as WhiteControlNoise
from ._bias import (
    RangeBias as RangeBias,
    SpeedCalibration as SpeedCalibration,
    SteeringBias as SteeringBias,
)
from ._noise import NoiseParams as NoiseParams
from ._range_bearing import RangeBearing as RangeBearing
