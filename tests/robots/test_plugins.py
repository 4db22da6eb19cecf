"""Robots of installed packages: a real distribution outside the repository (a package and its ``*.dist-info`` with
``entry_points.txt``) brings a robot through the ``gplab.robots`` entry points; broken ones are left out with their
reason, never a crash; a worker refuses one whose class does not load."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from orchestrator.client.shell import ExitCode
from robots import cards, plugins
from robots.cards import spec_from_data
from schemas.errors import SpecError
from schemas.robots import CustomRobotConfig
from tests.helpers.plugin_dist import on_path, write_dist, write_pendulum
from tests.helpers.procs import ROOT

BROKEN_CARD = '''from typing import Literal
from lab_pendulum.card import Config as Base, card
from robots.cards import RobotEntry
NUMBER = 3
class Config(Base):
    name: Literal["lab_noclass"] = "lab_noclass"
def noclass():
    return RobotEntry("lab_noclass", Config, card, "lab_broken.nosuch:Robot")
def failing():
    raise RuntimeError("the lab's card server is down")
'''
#: Entry point name -> (what it names, the reason it is left out).
BROKEN = {
    "lab_gone": ("lab_gone.card:entry", "lab_gone.card:entry does not load: ModuleNotFoundError: No module named "
                 "'lab_gone'"),
    "lab_int": ("lab_broken.card:NUMBER", "lab_broken.card:NUMBER is a int, not a robots.cards.RobotEntry"),
    "cartpole": ("lab_pendulum.card:entry", "'cartpole' is the name of a robot the lab already has"),
    "lab_other": ("lab_pendulum.card:entry", "the entry point is named 'lab_other' but its RobotEntry is named "
                  "'lab_pendulum'"),
    "lab_fails": ("lab_broken.card:failing", "does not load: RuntimeError: the lab's card server is down"),
}


def site(tmp_path: Path) -> Path:
    s = write_pendulum(tmp_path / "site")
    write_dist(s, "lab-broken", {**{k: v for k, (v, _) in BROKEN.items()}, "lab_noclass": "lab_broken.card:noclass"},
               {"lab_broken/__init__.py": "", "lab_broken/card.py": BROKEN_CARD})
    return s


def spec(name: str = "lab_pendulum", **robot: float) -> dict[str, object]:
    return {"name": "plug", "robot": {"name": name, **robot}, "task": {"name": "swingup", "duration_s": 1.0},
            "algorithm": {"kind": "random", "bounds": [[-1, 1]] * 2, "batch_size": 2}, "budget": {"max_trials": 4}}


def test_a_plugin_joins_and_broken_ones_are_left_out_with_their_reason(tmp_path: Path) -> None:
    assert "lab_pendulum" not in cards.robot_names()
    with on_path(site(tmp_path)) as left_out:
        assert set(left_out) == set(BROKEN)
        for name, (_, reason) in BROKEN.items():
            assert reason in left_out[name], (name, left_out[name])
        assert {"lab_pendulum", "lab_noclass"} <= set(cards.robot_names())
        assert cards.entry("cartpole").robot == "robots.cartpole.robot:CartPole"  # the built-in is kept
        s = spec_from_data(spec(length=0.4))
        assert isinstance(s.robot, CustomRobotConfig) and cards.card_for(s.robot).task("swingup").cost is not None
        assert cards.card_for(s.robot).task("swingup").cost.target == [0.0, 0.4]  # type: ignore[union-attr]
        with pytest.raises(SpecError, match=r"robot\.length: Input should be greater than 0\.05"):
            spec_from_data(spec(length=0.01))
        with pytest.raises(SpecError, match=r"robot\.name: unknown robot 'lab_int'.*plug-in robot 'lab_int': "
                                            r"lab_broken\.card:NUMBER is a int"):
            spec_from_data(spec("lab_int"))
    assert "lab_pendulum" not in cards.robot_names() and not plugins.problems()


ROLLOUT = """
import json
from robots.cards import spec_from_data
from schemas.messages import RolloutJob
from schemas.specs import LinearPolicySpec, TrialSpec
from workers.sim.rollout import run_rollout
s = spec_from_data(json.loads(input()))
job = RolloutJob(experiment_id="plug", trial_index=0, robot=s.robot, task=s.task,
                 trial=TrialSpec(policy=LinearPolicySpec(weights=[[-2.0, -0.5]]), seed=4))
traj = run_rollout(job)
print(json.dumps({"steps": traj.result.steps, "reason": traj.result.failure_reason, "x0": traj.states[0].tolist(),
                  "umax": float(abs(traj.actions).max())}))
"""


def test_a_process_with_the_package_on_its_path_rolls_the_plugin_out(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site(tmp_path)), str(ROOT)]))
    out = subprocess.run([sys.executable, "-c", ROLLOUT], cwd=tmp_path, env=env, input=json.dumps(spec()),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["steps"] == 20 and got["reason"] is None and 0 < got["umax"] <= 2.5
    assert abs(got["x0"][0]) < 0.5  # the card's start: hanging, std 0.05
    assert "plug-in robot 'lab_int' left out: lab_broken.card:NUMBER is a int" in out.stderr  # said, not raised


@pytest.mark.parametrize(("robot", "line"), [
    ("lab_int", "gplab worker: unknown robot 'lab_int'; expected one of ("),
    ("lab_noclass", "gplab worker: robot 'lab_noclass': its simulation class lab_broken.nosuch:Robot does not load: "
                    "ModuleNotFoundError: No module named 'lab_broken.nosuch'"),
])
def test_the_worker_refuses_a_plugin_it_cannot_run(tmp_path: Path, robot: str, line: str) -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site(tmp_path)), str(ROOT)]))
    out = subprocess.run([sys.executable, "-m", "workers.sim", "--robot", robot, "--connect", "tcp/127.0.0.1:9",
                          "--data-dir", str(tmp_path)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == ExitCode.REFUSED, out.stderr
    assert line in out.stderr, out.stderr
    if robot == "lab_int":  # the plug-in's reason follows the known names
        assert "'lab_pendulum', 'mjcf') (plug-in robot 'lab_int': lab_broken.card:NUMBER is a int" in out.stderr
