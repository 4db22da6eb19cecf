"""The arm: generated model, kinematics against MuJoCo, inverse kinematics, cost, success, limits."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from robots.arm.model import arm_mjcf
from robots.arm.robot import Arm
from robots.arm.task import INITIAL_STD, SUCCESS_RADIUS, hand_position, inverse_kinematics
from robots.cards import load_spec
from schemas.algorithms import PilcoConfig
from schemas.robots import ArmConfig
from schemas.specs import TaskConfig

ROOT = Path(__file__).resolve().parents[2]


def arm(duration: float = 3.0, **over: object) -> Arm:
    return Arm(ArmConfig(**over), TaskConfig(name="reach", duration_s=duration))  # type: ignore[arg-type]


def test_model_follows_the_config() -> None:
    cfg = ArmConfig(link_lengths=(0.4, 0.3), link_masses=(1.5, 0.5), damping=0.2, max_torque=3.0,
                    joint_limit=2.0, target=(0.3, 0.3), dt=0.02, substeps=4)
    m = mujoco.MjModel.from_xml_string(arm_mjcf(cfg))
    assert m.opt.timestep == pytest.approx(0.005)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_allclose(m.opt.gravity, 0.0)
    upper, fore = m.body("upper_arm"), m.body("forearm")
    assert upper.mass[0] == pytest.approx(1.5) and fore.mass[0] == pytest.approx(0.5)
    np.testing.assert_allclose(upper.ipos, [0.2, 0, 0])
    assert upper.inertia[2] == pytest.approx(1.5 * 0.4**2 / 12)  # uniform rod about its centre, turning in x-y
    np.testing.assert_allclose(m.dof_damping, [0.2, 0.2])
    assert not m.jnt_limited[m.joint("shoulder").id]
    np.testing.assert_allclose(m.jnt_range[m.joint("elbow").id], [-2.0, 2.0])
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-3.0, 3.0]] * 2)
    np.testing.assert_allclose(m.site("target").pos[:2], [0.3, 0.3])


def test_hand_matches_mujoco_kinematics() -> None:
    robot = arm(link_lengths=(0.6, 0.35))
    rng = np.random.default_rng(0)
    robot.reset(rng)
    for _ in range(6):
        s = np.concatenate([rng.uniform(-3, 3, 1), rng.uniform(-2.5, 2.5, 1), rng.normal(size=2)])
        robot.set_state(s)
        np.testing.assert_allclose(robot.hand_position(), hand_position(s, (0.6, 0.35)), atol=1e-12)


def test_inverse_kinematics_and_target_state() -> None:
    for point in ((0.6, 0.4), (-0.2, 0.5), (0.3, -0.7), (0.999, 0.0)):
        q1, q2 = inverse_kinematics(point, (0.5, 0.5))
        assert q2 >= 0
        np.testing.assert_allclose(hand_position(np.array([q1, q2, 0, 0]), (0.5, 0.5)), point, atol=1e-9)
    with pytest.raises(ValueError, match="out of reach"):
        inverse_kinematics((1.2, 0.0), (0.5, 0.5))
    robot = arm()
    assert robot.target[2:].tolist() == [0.0, 0.0]
    robot.reset(np.random.default_rng(0))
    robot.set_state(robot.target)
    np.testing.assert_allclose(robot.hand_position(), [0.6, 0.4], atol=1e-12)


def test_cost_is_saturating_on_the_hand_distance() -> None:
    task = arm().task
    stretched = np.zeros(4)  # hand at (1, 0), target (0.6, 0.4)
    d = math.hypot(0.4, 0.4)
    assert task.cost(stretched) == pytest.approx(1 - math.exp(-(d**2) / (2 * 0.25**2)))
    assert task.cost(task.target + np.array([0, 0, 3.0, -2.0])) == pytest.approx(0.0, abs=1e-12)  # speed is free
    assert arm().task.cost(stretched) > Arm(ArmConfig(), TaskConfig(name="reach", cost_width=0.5)).task.cost(stretched)
    states = np.random.default_rng(1).normal(size=(9, 4))
    np.testing.assert_allclose(task.costs(states), [task.cost(s) for s in states])


def test_success_needs_the_last_half_second_within_two_cm() -> None:
    task = arm().task  # dt 0.05: 10 steps
    assert task.success_steps == 10
    q1, q2 = task.target[:2]
    near = np.array([[q1 + 0.015 / math.hypot(0.6, 0.4), q2, 0, 0]] * 10)  # about 1.5 cm off
    far = np.zeros((20, 4))
    assert task.distances(near).max() < SUCCESS_RADIUS
    assert task.success(np.concatenate([far, near]))
    assert not task.success(np.concatenate([near, far]))
    assert not task.success(near[:-1])
    assert task.success(task.costs(np.concatenate([far, near])))
    assert not task.success(task.costs(np.concatenate([near, far])))


def test_initial_state_near_zero() -> None:
    task = arm().task
    draws = np.array([task.initial_state(np.random.default_rng(s)) for s in range(3000)])
    np.testing.assert_allclose(draws.mean(0), 0.0, atol=0.005)
    np.testing.assert_allclose(draws.std(0), INITIAL_STD, rtol=0.06)


def test_pd_controller_reaches_and_holds() -> None:
    robot = arm()
    for seed in range(3):
        s = robot.reset(np.random.default_rng(seed))
        states = []
        for _ in range(robot.steps):
            s = robot.step(10.0 * (robot.target[:2] - s[:2]) - 2.0 * s[2:])[0]
            states.append(s)
        assert robot.success(np.array(states))


def test_elbow_limit_and_torque_bound_hold() -> None:
    robot = arm(duration=3.0)
    robot.reset(np.random.default_rng(0))
    q2 = [robot.step(np.array([0.0, 50.0]))[0][1] for _ in range(robot.steps)]
    limit = robot.config.joint_limit
    assert max(q2) < limit + 0.02 and q2[-1] == pytest.approx(limit, abs=0.005)  # held at the (soft) limit
    np.testing.assert_array_equal(robot.data.ctrl, [0.0, robot.config.max_torque])


def test_pilco_example_validates() -> None:
    spec = load_spec(ROOT / "examples" / "arm-pilco-reach.yaml")
    assert spec.robot.name == "arm" and spec.task.name == "reach"
    assert isinstance(spec.algorithm, PilcoConfig)
