"""The card of a lab's own robot (robots/user/cards.py): names checked against the model, the cost as data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from robots.user.cards import NO_RETURN_SUCCESS, gym_card, mjcf_card, mjcf_problems
from schemas.errors import SpecError
from schemas.user_robots import DEFAULT_MJCF, GymRobotConfig, MjcfRobotConfig, UserTask, sha256_text
from workers.robot_models import saturating_cost


def test_default_pendulum_card_and_its_wrapping_cost() -> None:
    card = mjcf_card(MjcfRobotConfig())
    assert card.state_names == ("hinge", "hinge_dot") and card.angle_indices == (0,)
    assert card.action_low == (-2.5,) and card.action_high == (2.5,)  # the model's ctrlrange
    cost = saturating_cost(card, "swingup", 0.5)
    for theta in (0.0, 1.0, math.pi, 3 * math.pi, -math.pi + 0.3):
        # sin/cos rows: |y - y*|^2 = 2 - 2 cos(theta - pi), so the cost wraps with the angle.
        expect = 1.0 - math.exp(-(2.0 - 2.0 * math.cos(theta - math.pi)) / (2 * 0.25))
        got = float(cost(torch.tensor([theta, 5.0], dtype=torch.float64)))  # velocity weight 0: not seen
        assert got == pytest.approx(expect, abs=1e-12)
    assert card.task("swingup").success.steps == 10  # 0.5 s held at dt 0.05


def test_weights_scale_the_rows_and_constraints_follow_state_order() -> None:
    task = UserTask(name="hold", target={"hinge": 1.0, "hinge_dot": 0.5}, weights={"hinge_dot": 4.0},
                    constraints=[{"coeffs": {"hinge_dot": 1.0}, "upper": 3.0}])
    card = mjcf_card(MjcfRobotConfig(tasks=[task], angles=[]))
    c = card.task("hold").cost
    assert c is not None and c.task_map == [[0.0, 2.0]] and c.target == [1.0]  # sqrt(4) e_1 against 2 * 0.5
    assert card.task("hold").constraints[0].coeffs == [0.0, 1.0]


def test_names_the_model_lacks_are_refused_one_line_each() -> None:
    cfg = MjcfRobotConfig(joints=["hinge", "knee"], angles=["hinge"], actuators=[{"name": "motor"}, {"name": "m2"}])
    lines = mjcf_problems(cfg)
    assert lines == ["robot.joints: the model has no joint 'knee'; its joints: ['hinge']",
                     "robot.actuators: the model has no actuator 'm2'; its actuators: ['motor']"]
    with pytest.raises(SpecError, match="no joint 'knee'"):
        mjcf_card(cfg)


@pytest.mark.parametrize(("xml", "expect"), [
    ("<mujoco><worldbody>", "not valid XML"),
    ("<robot/>", "root element is <mujoco>"),
    ('<mujoco><include file="other.xml"/></mujoco>', "refers to other files"),
])
def test_bad_models_are_refused(xml: str, expect: str) -> None:
    assert expect in mjcf_problems(MjcfRobotConfig(xml=xml))[0]


def test_the_model_text_is_hash_checked_and_bounded() -> None:
    assert MjcfRobotConfig().sha256 == sha256_text(DEFAULT_MJCF)
    with pytest.raises(ValidationError, match="altered"):
        MjcfRobotConfig(xml=DEFAULT_MJCF + " ", sha256=sha256_text(DEFAULT_MJCF))
    with pytest.raises(ValidationError, match="at most 524288 characters"):
        MjcfRobotConfig(xml="<mujoco>" + " " * 600_000 + "</mujoco>")
    with pytest.raises(ValidationError, match="angles must be joints"):
        MjcfRobotConfig(angles=["elbow"])


def test_gym_card_defaults_and_missing_facts() -> None:
    card = gym_card(GymRobotConfig())  # Pendulum-v1 with its facts
    assert card.state_names == ("cos_theta", "sin_theta", "theta_dot") and card.dt == 0.05
    start = card.task("swingup").start  # the environment's own reset, planned from its moment fit
    assert start is not None and start.std["cos_theta"] == pytest.approx(0.5**0.5)
    other = GymRobotConfig(env_id="InvertedPendulum-v5")
    assert other.tasks[0].cost == "reward" and not other.complete
    with pytest.raises(SpecError, match="leaves out states, actions, dt"):
        gym_card(other)
    reward = gym_card(GymRobotConfig.model_validate({**other.model_dump(), "states": [{"name": "x"}], "actions": [
        {"name": "f", "low": -3.0, "high": 3.0}], "dt": 0.04}))
    t = reward.task("task")
    assert t.cost is None and t.success.kind == "return" and t.success.above == NO_RETURN_SUCCESS


def test_task_names_unknown_states_are_refused() -> None:
    with pytest.raises(SpecError, match=r"robot.tasks.swingup.target: unknown states \['knee'\]"):
        mjcf_card(MjcfRobotConfig(tasks=[UserTask(name="swingup", target={"knee": 1.0})]))
    with pytest.raises(ValidationError, match="either target and weights or task_map"):
        UserTask(target={"x": 1.0}, task_map=[[1.0]], task_target=[0.0])


def test_card_task_evaluates_the_cost_the_planner_plans_with() -> None:
    from robots.user.task import CardTask
    from schemas.specs import TaskConfig

    cfg = MjcfRobotConfig(tasks=[UserTask(name="swingup", target={"hinge": math.pi}, weights={"hinge": 1.0,
                                                                                              "hinge_dot": 0.1},
                                          constraints=[{"coeffs": {"hinge_dot": 1.0}, "upper": 8.0}])])
    card = mjcf_card(cfg)
    task = CardTask(TaskConfig(name="swingup", cost_width=0.4), card, cfg.tasks[0].target, card.dt)
    planner = saturating_cost(card, "swingup", 0.4)
    rng = np.random.default_rng(3)
    states = rng.normal(0.0, 3.0, size=(50, 2))
    got = task.costs(states)
    want = [float(planner(torch.tensor(s, dtype=torch.float64))) for s in states]
    assert np.allclose(got, want, atol=1e-12)
    assert task.violated(np.array([0.0, 8.5])) and not task.violated(np.array([0.0, 7.9]))
    assert np.allclose(task.target, [math.pi, 0.0])
    upright = np.tile([math.pi, 0.0], (12, 1))
    assert task.success(upright) and not task.success(upright[:5])
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        task.distances(np.zeros(3))


def test_a_task_map_through_a_state_map_places_a_double_pendulum_tip() -> None:
    # Relative hinge angles q1, q2 (0 hanging): r = [q1, q1 + q2], tip = (l sin r0 + l sin r1, -l cos r0 - l cos r1).
    l = 0.5
    task = UserTask(name="swingup", state_map=[[1, 0, 0, 0], [1, 1, 0, 0]], map_angles=[0, 1],
                    task_map=[[0, 0, l, 0, l, 0], [0, 0, 0, -l, 0, -l]], task_target=[0.0, 2 * l])
    two = DEFAULT_MJCF.replace('<site name="tip" pos="0 0 -0.5"/>', '''<body pos="0 0 -0.5">
        <joint name="elbow" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/></body>''').replace(
        '</actuator>', '<motor name="m2" joint="elbow" ctrlrange="-2 2"/></actuator>')
    cfg = MjcfRobotConfig(xml=two, joints=["hinge", "elbow"], angles=["hinge", "elbow"],
                          actuators=[{"name": "motor"}, {"name": "m2"}], tasks=[task])
    card = mjcf_card(cfg)
    cost = saturating_cost(card, "swingup", 0.5)
    upright = torch.tensor([math.pi, 0.0, 0.0, 0.0], dtype=torch.float64)  # both links up: the tip at (0, 1)
    assert float(cost(upright)) == pytest.approx(0.0, abs=1e-12)
    folded = torch.tensor([math.pi, math.pi, 0.0, 0.0], dtype=torch.float64)  # second link back down: tip at (0, 0)
    assert float(cost(folded)) == pytest.approx(1 - math.exp(-1.0 / (2 * 0.25)), abs=1e-12)
    bad = task.model_copy(update={"task_map": [[0.0, 1.0]]})
    with pytest.raises(SpecError, match="task_map must be 2 x 6"):
        mjcf_card(cfg.model_copy(update={"tasks": [bad]}))
