"""The planar biped: MJCF model (:mod:`.model`), ``walk`` task (:mod:`.task`), robot (:mod:`.robot`)
and its 8-parameter finite-state-machine gait controller (:mod:`.gait`, search box
:data:`GAIT_BOUNDS`)."""

from robots.biped.gait import GAIT_BOUNDS, GAIT_PARAM_NAMES, REFERENCE_GAIT, GaitController
from robots.biped.robot import Biped

__all__ = ["GAIT_BOUNDS", "GAIT_PARAM_NAMES", "REFERENCE_GAIT", "Biped", "GaitController"]
