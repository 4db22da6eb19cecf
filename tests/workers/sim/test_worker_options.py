"""The worker's robot options: ``--robot gym:ENV_ID`` and ``--robot-card FILE`` are checked before the worker joins
the lab; a worker process refuses what it cannot run with the reason and exit code REFUSED, and connects nowhere.
The robot it serves is the config's name (the scheduling key ``spec.robot.name``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from orchestrator.client.shell import ExitCode
from schemas.messages import Lease, RolloutJob
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec
from schemas.user_robots import GymRobotConfig, MjcfRobotConfig
from tests.helpers.procs import ROOT
from workers.runtime import JobContext
from workers.sim.options import worker_robot
from workers.sim.service import build_parser, rollout_handler

PENDULUM = """<mujoco model="pendulum">
  <worldbody><body name="pole" pos="0 0 1">
    <joint name="hinge" type="hinge" axis="0 1 0"/>
    <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/>
  </body></worldbody>
  <actuator><motor name="motor" joint="hinge" ctrlrange="-2 2" ctrllimited="true"/></actuator>
</mujoco>
"""


def worker(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """The worker process with ``args``, pointed at an endpoint nothing listens on (it must not get that far)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "workers.sim", *args, "--connect", "tcp/127.0.0.1:9", "--data-dir",
                           str(tmp_path / "data")], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(("args", "line"), [
    (["--robot", "gym:NoSuchEnv-v9"], "gplab worker: gym:NoSuchEnv-v9: "),
    (["--robot", "gym:CartPole-v1"], "gplab worker: gym:CartPole-v1: "),  # a Discrete action space
    (["--robot", "gym:"], "gplab worker: --robot gym:ENV_ID names no environment"),
    (["--robot", "unicycle"], "gplab worker: unknown robot 'unicycle'; expected one of ("),
    (["--robot-card", "missing.yaml"], "gplab worker: --robot-card missing.yaml: missing.yaml: cannot read the robot "
                                       "card: No such file or directory"),
    (["--robot-card", "arm.yaml"], "gplab worker: --robot-card arm.yaml: robot.joints: the model has no joint "
                                   "'elbow'; its joints: ['hinge']"),
    (["--robot-card", "nomodel.yaml"], "gplab worker: --robot-card nomodel.yaml: robot.model: "),
    (["--robot-card", "env.yaml"], "gplab worker: --robot-card env.yaml: "),
])
def test_the_worker_refuses_a_robot_it_cannot_run(tmp_path: Path, args: list[str], line: str) -> None:
    (tmp_path / "pendulum.xml").write_text(PENDULUM, encoding="utf-8")
    (tmp_path / "arm.yaml").write_text("{name: mjcf, model: pendulum.xml, joints: [elbow], angles: []}\n")
    (tmp_path / "nomodel.yaml").write_text("robot: {name: mjcf, model: nowhere.xml}\n")
    (tmp_path / "env.yaml").write_text('{"name": "gym", "env_id": "NoSuchEnv-v9"}\n')
    out = worker(tmp_path, *args)
    assert out.returncode == ExitCode.REFUSED, out.stderr
    assert line in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) <= 3, out.stderr  # the reason, no traceback
    if "gym:" in line and "names no" not in line:
        assert len(out.stderr.split(line, 1)[1].strip()) > 10  # the environment's reason follows


def test_a_robot_card_file_is_built_once_per_task_and_served_by_its_name(tmp_path: Path) -> None:
    (tmp_path / "pendulum.xml").write_text(PENDULUM, encoding="utf-8")
    card = tmp_path / "card.yaml"
    card.write_text("robot:\n  name: mjcf\n  model: pendulum.xml\n  tasks:\n    - {name: up, target: {hinge: 3.14}}\n"
                    "    - {name: down, target: {hinge: 0.0}}\n")
    robot = worker_robot(None, card)
    assert robot.refusal is None and robot.name == "mjcf"
    assert isinstance(robot.config, MjcfRobotConfig) and robot.config.xml == PENDULUM
    env = tmp_path / "env.json"
    env.write_text('{"name": "gym", "env_id": "Pendulum-v1", "tasks": [{"name": "t", "start": "reset", '
                   '"cost": "reward"}]}')
    robot = worker_robot(None, env)
    assert robot.refusal is None and robot.name == "gym"
    assert isinstance(robot.config, GymRobotConfig) and robot.config.complete and robot.config.dt == 0.05
    assert worker_robot("gym:Pendulum-v1", None).name == "gym" and worker_robot("gym:Pendulum-v1", None).refusal is None


def test_the_help_names_the_options() -> None:
    text = " ".join(build_parser().format_help().split())
    assert "--robot ROBOT" in text and "gym:ENV_ID" in text and "--robot-card FILE" in text
    assert "the worker serves the config's name (mjcf, gym, ...)" in text
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--robot", "cartpole", "--robot-card", "x.yaml"])


def test_a_gym_worker_fails_a_job_whose_environment_it_cannot_make_for_good() -> None:
    robot = GymRobotConfig.model_validate({
        "name": "gym", "env_id": "NoSuchEnv-v9", "dt": 0.05, "states": [{"name": "a"}],
        "actions": [{"name": "u", "low": -1.0, "high": 1.0}], "tasks": [{"name": "t", "start": "reset",
                                                                      "cost": "reward"}]})
    job = RolloutJob(experiment_id="e", trial_index=0, robot=robot, task=TaskConfig(name="t", duration_s=0.5),
                     trial=TrialSpec(policy=RandomPolicySpec(), seed=0))
    lease = Lease(lease_id="l-1", job_id=1, attempt=1, ttl_s=5.0, job=job)
    done = rollout_handler("w-1")(lease, JobContext(lease))
    assert done.outcome == "failed" and not done.retryable
    assert done.failure_reason is not None and "NoSuchEnv-v9" in done.failure_reason
