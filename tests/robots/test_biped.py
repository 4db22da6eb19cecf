"""The biped: generated model, kinematics against MuJoCo, start state, falls, graded cost, success."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from robots.biped.gait import SWING_TARGET_RANGE, GaitController, center_of_mass_x
from robots.biped.model import FOOT_RADIUS, HIP_RANGE, KNEE_MAX, TORSO_LENGTH, biped_mjcf
from robots.biped.robot import JOINTS, Biped
from robots.biped.task import FALL_PENALTY, IDX, STATE_NAMES, SUCCESS_DISTANCE, SURVIVAL_REWARD, fallen
from schemas.robots import BipedConfig
from schemas.specs import TaskConfig


def biped(duration: float = 2.0, **over: float) -> Biped:
    return Biped(BipedConfig(**over), TaskConfig(name="walk", duration_s=duration))


def test_model_follows_the_config() -> None:
    cfg = BipedConfig(torso_mass=5.0, thigh_mass=1.2, shank_mass=0.7, thigh_length=0.45, shank_length=0.35,
                      max_torque=30.0, friction=0.8, dt=0.01, substeps=5)
    m = mujoco.MjModel.from_xml_string(biped_mjcf(cfg))
    assert m.opt.timestep == pytest.approx(0.002)
    assert [m.joint(i).name for i in range(m.njnt)] == list(JOINTS)
    assert m.body("torso").mass[0] == pytest.approx(5.0)
    for side in ("left", "right"):
        assert m.body(f"thigh_{side}").mass[0] == pytest.approx(1.2)
        assert m.body(f"shank_{side}").mass[0] == pytest.approx(0.7)
        np.testing.assert_allclose(m.body(f"shank_{side}").pos, [0, 0, -0.45])
        np.testing.assert_allclose(m.jnt_range[m.joint(f"hip_{side}").id], HIP_RANGE)
        np.testing.assert_allclose(m.jnt_range[m.joint(f"knee_{side}").id], [0.0, KNEE_MAX])
        assert m.geom(f"foot_{side}").friction[0] == pytest.approx(0.8)
    assert m.nu == 4
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-30.0, 30.0]] * 4)
    assert m.geom("floor").friction[0] == pytest.approx(0.8)


def test_state_layout_and_kinematics_match_mujoco() -> None:
    robot = biped()
    assert robot.state_names == STATE_NAMES and robot.state_dim == 14
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = np.zeros(14)
        s[1] = 1.5
        s[2:7] = rng.uniform(-0.6, 0.6, 5)
        s[[4, 6]] = np.abs(s[[4, 6]])
        robot.set_state(s)
        np.testing.assert_array_equal(robot.state, s)
        feet = robot.kinematic_feet(s)
        for side, xz in robot.foot_positions().items():
            np.testing.assert_allclose(feet[side], xz, atol=1e-12)
        head = robot.data.site("head").xpos[[0, 2]]
        np.testing.assert_allclose(head, [s[0] + TORSO_LENGTH * np.sin(s[2]), s[1] + TORSO_LENGTH * np.cos(s[2])],
                                   atol=1e-12)


def test_center_of_mass_matches_mujoco() -> None:
    robot = biped()
    c = robot.config
    s = np.zeros(14)
    s[1] = 1.2
    s[2:7] = [0.2, 0.5, 0.7, -0.3, 0.2]
    s[7:] = np.random.default_rng(1).normal(size=7)
    robot.set_state(s)
    x, v = center_of_mass_x(s, (c.torso_mass, c.thigh_mass, c.shank_mass), c.thigh_length, c.shank_length)
    assert x == pytest.approx(robot.data.subtree_com[robot.model.body("torso").id][0], abs=1e-12)
    eps = 1e-6
    s2 = s.copy()
    s2[:7] += eps * s[7:]  # positions advanced along the velocity
    x2, _ = center_of_mass_x(s2, (c.torso_mass, c.thigh_mass, c.shank_mass), c.thigh_length, c.shank_length)
    assert v == pytest.approx((x2 - x) / eps, rel=1e-4)


def test_start_stands_on_the_ground() -> None:
    robot = biped(start_perturbation=0.05)
    starts = []
    for seed in range(10):
        s = robot.reset(np.random.default_rng(seed))
        starts.append(s)
        low = min(xz[1] for xz in robot.foot_positions().values())
        assert low == pytest.approx(FOOT_RADIUS, abs=1e-12)  # the lower foot touches the ground
        assert s[IDX["x"]] == 0.0 and s[IDX["z_dot"]] == 0.0
        assert 0.0 <= s[IDX["knee_left"]] <= KNEE_MAX and 0.0 <= s[IDX["knee_right"]] <= KNEE_MAX
        assert not robot.task.terminal(s)
    spread = np.std(starts, axis=0)
    assert np.all(spread[[2, 3, 5, 7, 9, 10, 11, 12, 13]] > 0.02)
    still = biped(start_perturbation=0.0).reset(np.random.default_rng(0))
    np.testing.assert_array_equal(still, biped().task.nominal_state())


def test_fall_detection() -> None:
    robot = biped()
    s = robot.task.nominal_state()
    assert not fallen(s, robot.leg_length)
    low, tipped, back = s.copy(), s.copy(), s.copy()
    low[IDX["z"]] = 0.59 * robot.leg_length
    tipped[IDX["pitch"]], back[IDX["pitch"]] = 0.81, -0.81
    assert fallen(np.array([low, tipped, back]), robot.leg_length).all()


def test_zero_torque_falls_and_the_fall_ends_the_trial() -> None:
    robot = biped(duration=3.0)
    s0 = robot.reset(np.random.default_rng(0))
    costs, states = [], [s0]
    terminated = False
    while not terminated:
        obs, cost, terminated = robot.step(np.zeros(4))
        states.append(obs)
        costs.append(cost)
    fall = robot.state.copy()
    assert robot.data.time < 2.0
    assert costs[-1] == pytest.approx(-(states[-1][0] - states[-2][0]) + FALL_PENALTY)
    survived = (len(costs) - 1) * robot.dt
    assert sum(costs) == pytest.approx(-(fall[0] - s0[0]) - SURVIVAL_REWARD * survived + FALL_PENALTY)
    time = robot.data.time
    for _ in range(5):  # after the fall nothing is simulated and nothing is charged
        obs, cost, terminated = robot.step(np.full(4, 40.0))
        assert cost == 0.0 and terminated and robot.cost(obs) == FALL_PENALTY  # the state cost of a fallen state
    np.testing.assert_array_equal(robot.state, fall)
    assert robot.data.time == time
    assert not robot.success(np.array(states[1:]))
    robot.reset(np.random.default_rng(0))
    assert not robot.terminated


def test_step_cost_is_distance_survival_and_the_penalty() -> None:
    task = biped().task
    a = task.nominal_state(0.0)
    b = task.nominal_state(0.3)
    assert task.step_cost(a, b) == pytest.approx(-0.3 - SURVIVAL_REWARD * task.dt)
    assert task.cost(b) == 0.0  # a state on its own walked nowhere and survived no time
    b[IDX["pitch"]] = 1.0
    assert task.step_cost(a, b) == pytest.approx(-0.3 + FALL_PENALTY)  # a fall earns no survival reward
    assert task.cost(b) == FALL_PENALTY


def total_cost(task, xs: np.ndarray, fall_at: int | None) -> float:
    """Total cost of a synthetic walk through hip positions ``xs`` that falls at step ``fall_at``."""
    states = [task.nominal_state(x) for x in xs]
    if fall_at is not None:
        states = states[: fall_at + 1]
        states[-1][IDX["z"]] = 0.1  # the hip dropped: a fall, which ends the trial
    return sum(task.step_cost(p, s) for p, s in itertools.pairwise(states))


def test_cost_grades_falls_by_the_time_survived() -> None:
    task = biped(duration=10.0).task
    steps = task.steps
    still = np.zeros(steps + 1)  # the same (zero) distance in every case: only survival differs
    early, late = total_cost(task, still, 20), total_cost(task, still, 400)
    stood = total_cost(task, still, None)
    assert stood < late < early  # falling late beats falling early; not falling beats both
    assert early - late == pytest.approx(SURVIVAL_REWARD * 380 * task.dt)
    assert stood == pytest.approx(-SURVIVAL_REWARD * steps * task.dt)
    # walking a little without falling beats a long dash that ends in a fall near the end
    walk = total_cost(task, np.linspace(0.0, 1.0, steps + 1), None)
    dash = total_cost(task, np.linspace(0.0, 8.0, steps + 1), steps - 1)
    assert walk < dash


def test_success_needs_distance_without_a_fall() -> None:
    task = biped().task
    walk = np.array([task.nominal_state(x) for x in np.linspace(0.02, 1.2, 60)])
    assert task.success(walk)
    assert not task.success(walk[: 40])  # short of SUCCESS_DISTANCE
    stumbled = walk.copy()
    stumbled[30, IDX["z"]] = 0.1
    assert not task.success(stumbled)
    costs = np.diff(np.concatenate([[0.0], walk[:, 0]])) * -1.0 - SURVIVAL_REWARD * task.dt
    assert task.success(costs) and -costs.sum() >= SUCCESS_DISTANCE
    assert not task.success(costs[:40])  # the survival reward does not count as distance
    costs[-1] += FALL_PENALTY
    assert not task.success(costs)
    assert not task.success(np.zeros((0, 14))) and not task.success(np.zeros(0))
    with pytest.raises(ValueError, match="history"):
        task.success(np.zeros((2, 2, 2)))


def test_unknown_task_refused() -> None:
    with pytest.raises(ValueError, match="not available"):
        Biped(BipedConfig(), TaskConfig(name="reach"))


def test_swing_target_is_clipped_to_its_range() -> None:
    """A large foot-placement gain cannot command the swing thigh beyond SWING_TARGET_RANGE (the
    legs would split): the torques equal those of a gait whose nominal target is the range's end."""
    robot = biped()
    s = robot.reset(np.random.default_rng(3))
    base = [0.2, 0.3, 0.8, 0.2, 0.0, 0.0, 0.0, 0.05]  # soft gains: no torque saturates
    for c_d, end in ((60.0, SWING_TARGET_RANGE[1]), (-60.0, SWING_TARGET_RANGE[0])):
        pushed = GaitController([*base[:5], c_d, *base[6:]], robot)
        at_end = GaitController([base[0], end, *base[2:]], robot)
        tau = pushed.act(s, 0)
        assert np.all(np.abs(tau) < robot.config.max_torque)
        np.testing.assert_allclose(tau, at_end.act(s, 0), atol=1e-12)
    # inside the range the feedback still acts
    gentle = GaitController([*base[:5], 0.5, *base[6:]], robot)
    assert not np.allclose(gentle.act(s, 0), GaitController(base, robot).act(s, 0))
