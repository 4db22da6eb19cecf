"""A real installed distribution outside the repository that brings a robot through the ``gplab.robots`` entry
points: its package and its ``*.dist-info`` (``METADATA``, ``entry_points.txt``) written into a folder that goes on
``sys.path`` / ``PYTHONPATH`` (``write_dist``, ``write_pendulum``, ``on_path``).

The robot, ``lab_pendulum``, is a one-joint MuJoCo pendulum whose card, task and simulation live in the package
``lab_pendulum`` (its ``card`` module imports no MuJoCo, as a plug-in's card module should).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from robots import plugins

_CARD = '''"""lab_pendulum's config and card (import-light)."""
from typing import Literal

from pydantic import Field

from robots.cards import RobotEntry
from schemas.base import Model
from schemas.robots import (ActionDim, DistanceSuccess, RobotCard, SaturatingCostCard, StartDistribution, StateDim,
                            TaskCard)


class Config(Model):
    name: Literal["lab_pendulum"] = "lab_pendulum"
    length: float = Field(0.5, gt=0.05, le=5)
    max_torque: float = Field(2.5, gt=0, le=100)
    dt: float = 0.05
    substeps: int = 10
    noise_std: float = 0.0


def card(config: Config) -> RobotCard:
    l = float(config.length)
    task = TaskCard(name="swingup", start=StartDistribution(std={"theta": 0.05, "theta_dot": 0.05}),
                    cost=SaturatingCostCard(angles=[0], task_map=[[0, 0, l, 0], [0, 0, 0, -l]], target=[0.0, l]),
                    success=DistanceSuccess(radius=0.1, steps=5))
    return RobotCard(name="lab_pendulum", states=[StateDim(name="theta", angle=True), StateDim(name="theta_dot")],
                     actions=[ActionDim(name="torque", low=-config.max_torque, high=config.max_torque)],
                     dt=config.dt, noise_std=config.noise_std, tasks=[task])


def entry() -> RobotEntry:
    return RobotEntry("lab_pendulum", Config, card, "lab_pendulum.robot:Pendulum")
'''

_ROBOT = '''"""lab_pendulum's simulation: a rod on a hinge in MuJoCo."""
import math

import mujoco
import numpy as np

from lab_pendulum.card import Config, card
from robots.base import DistanceTask, Robot

XML = """<mujoco><option timestep="{ts}"/><worldbody><body><joint name="hinge" type="hinge" axis="0 -1 0"
damping="0.01"/><geom type="capsule" fromto="0 0 0 0 0 -{l}" size="0.01" mass="1"/></body></worldbody>
<actuator><motor name="torque" joint="hinge" ctrlrange="-{u} {u}" ctrllimited="true"/></actuator></mujoco>"""


class SwingUp(DistanceTask):
    def __init__(self, config, robot_card, length):
        super().__init__(config, robot_card.dt)
        t = robot_card.task(config.name)
        mean, std = robot_card.start_vectors(config.name)
        self._mean, self._std, self.length = np.array(mean), np.array(std), length
        self.width = float(config.cost_width)
        self.success_radius, self.success_steps = t.success.radius, t.success.steps

    @property
    def target(self):
        return np.array([math.pi, 0.0])

    def initial_state(self, rng):
        return self._mean + self._std * rng.standard_normal(2)

    def distances(self, states):
        th = np.asarray(states, dtype=np.float64)[..., 0]
        return np.hypot(self.length * np.sin(th), -self.length * np.cos(th) - self.length)


class Pendulum(Robot):
    name = "lab_pendulum"
    config_type = Config

    @staticmethod
    def make_card(config):
        return card(config)

    def _build_model(self):
        c = self.config
        return mujoco.MjModel.from_xml_string(XML.format(ts=c.dt / c.substeps, l=c.length, u=c.max_torque))

    def _make_task(self, task_config):
        return SwingUp(task_config, self.card, self.config.length)

    def _read_state(self):
        return np.array([self.data.qpos[0], self.data.qvel[0]], dtype=np.float64)

    def _write_state(self, state):
        self.data.qpos[0], self.data.qvel[0] = np.asarray(state, dtype=np.float64).reshape(2)
'''


def write_dist(site: Path, dist: str, entry_points: Mapping[str, str], files: Mapping[str, str]) -> Path:
    """Write distribution ``dist`` 0.1 (its ``files`` by path relative to ``site`` and a dist-info declaring
    ``entry_points`` in the ``gplab.robots`` group) into ``site``; returns ``site``."""
    site.mkdir(parents=True, exist_ok=True)
    for rel, text in files.items():
        (site / rel).parent.mkdir(parents=True, exist_ok=True)
        (site / rel).write_text(text, encoding="utf-8")
    info = site / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir(exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n", encoding="utf-8")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[{plugins.GROUP}]\n{lines}", encoding="utf-8")
    return site


def write_pendulum(site: Path) -> Path:
    """The ``lab-pendulum`` distribution (robot ``lab_pendulum``, its entry point a function returning the
    RobotEntry) in ``site``; returns ``site``."""
    return write_dist(site, "lab-pendulum", {"lab_pendulum": "lab_pendulum.card:entry"},
                      {"lab_pendulum/__init__.py": '"""A lab\'s pendulum, outside gplab."""\n',
                       "lab_pendulum/card.py": _CARD, "lab_pendulum/robot.py": _ROBOT})


@contextmanager
def on_path(site: Path) -> Iterator[dict[str, str]]:
    """``site`` on ``sys.path`` with the plug-ins looked up again; yields what was left out. After: the plug-ins
    of ``site`` forgotten, its modules dropped, the path restored."""
    sys.path.insert(0, str(site))
    importlib.invalidate_caches()
    before = set(plugins.loaded())
    try:
        yield plugins.load(again=True)
    finally:
        sys.path.remove(str(site))
        importlib.invalidate_caches()
        for name in set(plugins.loaded()) - before:
            plugins.forget(name)
        for name in set(plugins.problems()):
            plugins.forget(name)
        for mod in [m for m in sys.modules if m.split(".")[0] in {p.name for p in site.iterdir()}]:
            del sys.modules[mod]
