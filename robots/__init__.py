"""Robots: one folder per robot (its card, MJCF model, task and simulation), the card registry, Gymnasium envs.

Modules: :mod:`robots.cards` (the robot cards by name and the robot checks of a spec: import-light, what the
orchestrator and the learner read), :mod:`robots.base` (the :class:`~robots.base.Robot` and task interfaces a
sim worker drives), :mod:`robots.registry` (robot classes by name: :func:`~robots.registry.make_robot`),
:mod:`robots.envs` (Gymnasium environments ``gplab/CartPole-v0``, ``gplab/Arm-v0``, ``gplab/Biped-v0``);
packages :mod:`robots.cartpole`, :mod:`robots.arm`, :mod:`robots.biped`, each with ``card``, ``model``,
``task`` and ``robot`` modules (and the biped's ``gait``), and :mod:`robots.user` (a lab's own robot: an MJCF file
or a Gymnasium environment named in a spec, its card from the config).

Importing this package imports nothing heavy (no MuJoCo, torch or Gymnasium). It registers the Gymnasium
environments when Gymnasium is already imported (``import gymnasium, robots``); :mod:`robots.envs` registers
them when it is imported, and :func:`register_envs` does so at any time.
"""

import sys

#: Gymnasium environment id per robot name (the entry point is :class:`robots.envs.RobotEnv`).
ENV_IDS: dict[str, str] = {"cartpole": "gplab/CartPole-v0", "arm": "gplab/Arm-v0", "biped": "gplab/Biped-v0"}


def register_envs() -> None:
    """Register ``gplab/CartPole-v0``, ``gplab/Arm-v0`` and ``gplab/Biped-v0`` with Gymnasium (idempotent), by
    entry-point string: MuJoCo is imported when an environment is made, not here."""
    import gymnasium

    for robot, env_id in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="robots.envs:RobotEnv", kwargs={"robot": robot})


if "gymnasium" in sys.modules:
    register_envs()

__all__ = ["ENV_IDS", "register_envs"]
