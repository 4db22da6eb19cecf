"""The MJCF robot: state and controls mapped by name, the card's period and bounds, MuJoCo as the model's authority.

Closed form: a free slider of mass ``m`` pushed by a constant force ``F`` under MuJoCo's semi-implicit Euler
(``v += a h``, then ``x += v h``) is at ``x_N = a h^2 N (N + 1) / 2`` after ``N`` physics steps of ``h``.
Refusals: names the model lacks, a joint of the wrong type (also one whose type comes from a ``<default>`` class,
which only MuJoCo sees), bounds outside ``ctrlrange``, a model MuJoCo cannot compile (a failed trial that is not
retried), a job whose model was altered after it was hashed.
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
from pydantic import ValidationError

from robots.registry import make_robot
from robots.user.mjcf import MjcfRobot, compile_mjcf
from schemas.errors import SpecError
from schemas.messages import Lease, RolloutJob
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec
from schemas.user_robots import MjcfRobotConfig
from workers.runtime import JobContext
from workers.sim.rollout import run_rollout
from workers.sim.service import rollout_handler

#: A slider (its type from a default class) and a two-link pendulum; four motors, one the card leaves out.
MODEL = """<mujoco model="rig">
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <default><default class="rail"><joint type="slide" axis="1 0 0"/></default></default>
  <worldbody>
    <body name="cart">
      <joint name="x" class="rail"/>
      <geom type="box" size="0.1 0.1 0.1" mass="2" contype="0" conaffinity="0"/>
    </body>
    <body name="upper" pos="0 1 1">
      <joint name="shoulder" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.03" mass="1" contype="0" conaffinity="0"/>
      <body name="lower" pos="0 0 -0.5">
        <joint name="elbow" type="hinge" axis="0 1 0"/>
        <geom type="cylinder" fromto="0 0 0 0 0 -0.5" size="0.03" mass="1" contype="0" conaffinity="0"/>
        <geom type="sphere" pos="0 0 -0.5" size="0.05" mass="0.1" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="push" joint="x" ctrlrange="-10 10"/>
    <motor name="elbow_motor" joint="elbow" ctrlrange="-3 3"/>
    <motor name="shoulder_motor" joint="shoulder" ctrlrange="-3 3"/>
    <motor name="unused" joint="shoulder" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


def rig(**overrides: object) -> MjcfRobotConfig:
    card: dict[str, object] = {
        "xml": MODEL, "joints": ["elbow", "x", "shoulder"], "angles": ["elbow", "shoulder"],
        "actuators": [{"name": "shoulder_motor", "low": -1.0, "high": 2.0}, {"name": "push"}],
        "dt": 0.05, "substeps": 10,
        "tasks": [{"name": "hold", "target": {"shoulder": 3.14159}, "weights": {"shoulder": 1.0}}],
    }
    return MjcfRobotConfig.model_validate({**card, **overrides})


def test_state_and_controls_map_by_name_in_the_cards_order() -> None:
    robot = make_robot(rig(), TaskConfig(name="hold", duration_s=1.0))
    assert isinstance(robot, MjcfRobot)
    assert robot.state_names == ("elbow", "x", "shoulder", "elbow_dot", "x_dot", "shoulder_dot")
    assert robot.action_names == ("shoulder_motor", "push") and robot.angle_indices == (0, 2)
    np.testing.assert_array_equal(robot.action_low, [-1.0, -10.0])  # the card's bound, then the model's ctrlrange
    np.testing.assert_array_equal(robot.action_high, [2.0, 10.0])
    assert robot.model.opt.timestep == pytest.approx(0.005)  # the card's dt / substeps, not the model's 0.01
    robot.reset(np.random.default_rng(0))
    s = np.array([0.3, -0.2, 1.1, 0.5, 0.7, -0.4])
    robot.set_state(s)
    m, d = robot.model, robot.data
    for k, j in enumerate(("elbow", "x", "shoulder")):
        assert d.qpos[m.jnt_qposadr[m.joint(j).id]] == s[k] and d.qvel[m.jnt_dofadr[m.joint(j).id]] == s[3 + k]
    np.testing.assert_array_equal(robot.state, s)
    robot.step(np.array([5.0, 7.0]))  # the shoulder's 5 clipped to the card's 2 (ctrlrange allows 3)
    ctrl = {m.actuator(i).name: float(d.ctrl[i]) for i in range(m.nu)}
    assert ctrl == {"push": 7.0, "elbow_motor": 0.0, "shoulder_motor": 2.0, "unused": 0.0}


def test_a_pushed_slider_follows_semi_implicit_euler() -> None:
    robot = make_robot(rig(), TaskConfig(name="hold", duration_s=1.0))
    robot.reset(np.random.default_rng(0))  # the default start: every state 0, the pendulum hangs at rest
    force, mass, h, steps = 4.0, 2.0, 0.005, 6
    for _ in range(steps):
        state, _, _ = robot.step(np.array([0.0, force]))
    n = steps * 10
    assert state[1] == pytest.approx(force / mass * h**2 * n * (n + 1) / 2, rel=1e-9)
    assert state[4] == pytest.approx(force / mass * h * n, rel=1e-9)
    np.testing.assert_allclose(state[[0, 2, 3, 5]], 0.0, atol=1e-12)


def test_the_cost_is_the_cards_saturating_cost_on_the_named_state() -> None:
    robot = make_robot(rig(), TaskConfig(name="hold", duration_s=1.0, cost_width=0.5))
    up = np.array([0.0, 0.0, 3.14159, 0.0, 0.0, 0.0])
    assert robot.cost(up) == pytest.approx(0.0, abs=1e-12)
    down = np.zeros(6)  # sin/cos rows: |(0, 1) - (sin 3.14159, cos 3.14159)|^2 ~ 4
    d2 = np.sin(3.14159) ** 2 + (1 - np.cos(3.14159)) ** 2
    assert robot.cost(down) == pytest.approx(1 - np.exp(-d2 / (2 * 0.25)), rel=1e-12)


@pytest.mark.parametrize(
    ("overrides", "line"),
    [
        ({"joints": ["elbow", "knee"], "angles": ["elbow"]}, "robot.joints: the model has no joint 'knee'"),
        ({"actuators": [{"name": "push"}, {"name": "wrist"}]}, "robot.actuators: the model has no actuator 'wrist'"),
        ({"angles": ["x"]}, "robot.angles: joint 'x' is a slide joint, not an angle"),  # its class: only MuJoCo knows
        ({"actuators": [{"name": "push", "low": -20.0, "high": 5.0}]},
         "robot.actuators: actuator 'push': the card's bounds [-20.0, 5.0] leave its ctrlrange [-10.0, 10.0]"),
    ],
)
def test_mujoco_refuses_a_card_that_does_not_fit(overrides: dict[str, object], line: str) -> None:
    config = rig(**overrides)
    if "knee" in str(overrides) or "wrist" in str(overrides):  # the early check at submit says so first
        with pytest.raises(SpecError, match=line.split(": ", 1)[1][:30]):
            make_robot(config, TaskConfig(name="hold"))
    with pytest.raises(SpecError) as e:
        compile_mjcf(config)
    assert any(m.startswith(line) for m in str(e.value).splitlines()), str(e.value)


def test_a_ball_joint_is_not_a_state() -> None:
    xml = MODEL.replace('<joint name="elbow" type="hinge" axis="0 1 0"/>', '<joint name="elbow" type="ball"/>')
    xml = xml.replace('<motor name="elbow_motor" joint="elbow" ctrlrange="-3 3"/>', "")
    config = rig(xml=xml)
    with pytest.raises(SpecError, match="joint 'elbow' is a ball joint; the state takes hinge and slide joints"):
        make_robot(config, TaskConfig(name="hold"))  # the card's check
    with pytest.raises(SpecError, match="joint 'elbow' is a ball joint"):
        compile_mjcf(config)  # MuJoCo's


BROKEN = MODEL.replace('joint="elbow" ctrlrange', 'joint="wrist" ctrlrange')  # names fine, transmission unknown


def test_a_model_mujoco_cannot_compile_is_refused_with_its_reason() -> None:
    with pytest.raises(SpecError, match=r"robot.xml: MuJoCo cannot compile the model arm.xml: .*wrist"):
        make_robot(rig(xml=BROKEN, model="arm.xml"), TaskConfig(name="hold"))


def job(config: MjcfRobotConfig) -> RolloutJob:
    return RolloutJob(experiment_id="e", trial_index=0, robot=config, task=TaskConfig(name="hold", duration_s=0.5),
                      trial=TrialSpec(policy=RandomPolicySpec(), seed=1))


def test_the_worker_fails_a_trial_whose_model_does_not_compile_without_a_retry() -> None:
    j = job(rig(xml=BROKEN))
    with pytest.raises(SpecError, match="cannot compile"):
        run_rollout(j)
    lease = Lease(lease_id="l-1", job_id=1, attempt=1, ttl_s=5.0, job=j)
    done = rollout_handler("w-1")(lease, JobContext(lease))
    assert done.outcome == "failed" and not done.retryable
    assert done.failure_reason is not None and "MuJoCo cannot compile the model" in done.failure_reason
    ok = job(rig())
    good = rollout_handler("w-1")(Lease(lease_id="l-2", job_id=2, attempt=1, ttl_s=5.0, job=ok),
                                  JobContext(Lease(lease_id="l-2", job_id=2, attempt=1, ttl_s=5.0, job=ok)))
    assert good.outcome == "done" and good.result is not None and good.result.steps == 10


def test_a_job_whose_model_was_altered_on_the_way_is_refused() -> None:
    wire = json.loads(job(rig()).model_dump_json())
    assert wire["robot"]["sha256"] and wire["robot"]["xml"] == MODEL
    RolloutJob.model_validate(wire)  # as sent: accepted
    wire["robot"]["xml"] = MODEL.replace('mass="2"', 'mass="20"')
    with pytest.raises(ValidationError, match="xml does not match its sha256"):
        RolloutJob.model_validate(wire)
    lease = json.loads(Lease(lease_id="l", job_id=1, attempt=1, ttl_s=5.0, job=job(rig())).model_dump_json())
    lease["job"]["robot"]["xml"] = wire["robot"]["xml"]
    with pytest.raises(ValidationError, match="xml does not match its sha256"):
        Lease.model_validate_json(json.dumps(lease))


def test_geometry_of_every_geom_type_is_drawable() -> None:
    from workers.monitoring.sim import GeomScene

    robot = make_robot(rig(), TaskConfig(name="hold"))
    scene = GeomScene(robot.model)
    types = {int(robot.model.geom_type[i]) for i in range(robot.model.ngeom)}
    assert {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER),
            int(mujoco.mjtGeom.mjGEOM_SPHERE)} <= types
    assert len(scene.geoms) == robot.model.ngeom and scene.dynamic
