"""Robots: MuJoCo models and task logic, one folder per robot (the physics side of a rollout).

A sim worker builds a robot with :func:`robots.registry.make_robot` from the ``robot`` and ``task``
configs of a rollout job, then drives it with ``reset`` / ``step``. Importing this package registers
the built-in robots (``cartpole``, ``arm``, ``biped``; :mod:`robots.registry`) and their Gymnasium
environments ``gplab/CartPole-v0``, ``gplab/Arm-v0``, ``gplab/Biped-v0`` (:mod:`robots.envs`). This
package imports only :mod:`schemas` (plus MuJoCo, NumPy and Gymnasium); :mod:`robots.base` is the robot interface.
"""

from robots.envs import ENV_IDS, RobotEnv, register_envs
from robots.registry import get_robot, make_robot, register_robot, robot_names

register_envs()

__all__ = ["ENV_IDS", "RobotEnv", "get_robot", "make_robot", "register_envs", "register_robot", "robot_names"]
