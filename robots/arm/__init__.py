"""The planar two-link arm: MJCF model (:mod:`.model`), ``reach`` task (:mod:`.task`), robot (:mod:`.robot`)."""

from robots.arm.robot import Arm

__all__ = ["Arm"]
