"""Policy kind ``gait``: the factory, the finite-state machine, and walking through ``run_rollout``."""

from __future__ import annotations

import numpy as np
import pytest

import workers.sim.gait as sim_gait
from robots.biped.card import GAIT_BOUNDS, GAIT_PARAM_NAMES
from robots.biped.gait import REFERENCE_GAIT, GaitController
from robots.biped.robot import Biped
from robots.biped.task import FALL_PENALTY, SURVIVAL_REWARD
from robots.cartpole.robot import CartPole
from schemas.errors import SpecError
from schemas.messages import RolloutJob
from schemas.robots import BipedConfig, CartPoleConfig
from schemas.specs import GAIT_PARAMS, GaitPolicySpec, TaskConfig, TrialSpec
from workers.sim.policies import build_policy, policy_kinds
from workers.sim.rollout import run_rollout

#: A gait that cannot walk: slow, limp, straight swing knee, thigh kicked far forward, torso leaning.
KICK = (0.5, 0.8, 0.0, 0.6, 0.3, 2.0, 1.0, 0.2)


def biped(duration: float = 5.0) -> Biped:
    return Biped(BipedConfig(), TaskConfig(name="walk", duration_s=duration))


def job(params: tuple[float, ...], seed: int = 0, duration: float = 5.0) -> RolloutJob:
    return RolloutJob(experiment_id="gait", trial_index=0, robot=BipedConfig(),
                      task=TaskConfig(name="walk", duration_s=duration),
                      trial=TrialSpec(policy=GaitPolicySpec(params=list(params)), seed=seed))


def test_bounds_are_published() -> None:
    assert len(GAIT_BOUNDS) == len(GAIT_PARAM_NAMES) == GAIT_PARAMS == 8
    assert all(lo < hi for lo, hi in GAIT_BOUNDS)
    assert all(lo <= v <= hi for v, (lo, hi) in zip(REFERENCE_GAIT, GAIT_BOUNDS, strict=True))
    assert sim_gait.GAIT_BOUNDS is GAIT_BOUNDS


def test_factory_is_registered_and_checks_its_input() -> None:
    assert "gait" in policy_kinds()
    robot = biped()
    policy = build_policy(GaitPolicySpec(params=list(REFERENCE_GAIT)), robot, np.random.default_rng(0))
    assert isinstance(policy, GaitController)
    from_mapping = build_policy({"kind": "gait", "params": list(REFERENCE_GAIT)}, robot, np.random.default_rng(0))
    assert isinstance(from_mapping, GaitController)
    cartpole = CartPole(CartPoleConfig(), TaskConfig(name="balance"))
    with pytest.raises(SpecError, match="biped"):
        build_policy(GaitPolicySpec(params=list(REFERENCE_GAIT)), cartpole, np.random.default_rng(0))
    with pytest.raises(SpecError, match="positive"):
        build_policy(GaitPolicySpec(params=[0.0, *REFERENCE_GAIT[1:]]), robot, np.random.default_rng(0))
    with pytest.raises(SpecError, match="invalid gait"):
        build_policy({"kind": "gait", "params": [1.0, 2.0]}, robot, np.random.default_rng(0))
    with pytest.raises(ValueError, match="8 finite"):
        GaitController([1.0] * 7, robot)


def test_phase_machine_alternates_and_torques_stay_bounded() -> None:
    robot = biped(duration=2.0)
    gait = GaitController(REFERENCE_GAIT, robot)
    s = robot.reset(np.random.default_rng(0))
    front = 0 if robot.kinematic_feet(s)["left"][0] > robot.kinematic_feet(s)["right"][0] else 1
    swings, torques = [], []
    for k in range(robot.steps):
        u = gait.act(s, k)
        swings.append(gait.swing)
        torques.append(u)
        s = robot.step(u)[0]
    assert swings[0] == front  # the front leg swings first
    changes = np.flatnonzero(np.diff(swings))
    assert len(changes) == gait.steps_taken >= 6  # legs swap at every step
    assert np.all(np.abs(torques) <= robot.config.max_torque)
    # t = 0 restarts the machine
    gait.act(robot.reset(np.random.default_rng(0)), 0)
    assert gait.steps_taken == 0 and gait.phase == 0 and gait.swing == front


def test_reference_gait_walks_without_falling() -> None:
    for seed in range(3):
        traj = run_rollout(job(REFERENCE_GAIT, seed=seed))
        distance = traj.states[-1, 0] - traj.states[0, 0]
        assert traj.result.failure_reason is None and traj.result.success
        assert distance / 5.0 >= 0.3, distance
        assert traj.result.total_cost == pytest.approx(-distance - SURVIVAL_REWARD * 5.0)  # 5 s survived


def test_falls_are_in_the_cost() -> None:
    traj = run_rollout(job(KICK, seed=1))
    assert traj.result.failure_reason is None and not traj.result.success
    fall = np.flatnonzero(traj.costs > FALL_PENALTY / 2)
    assert len(fall) == 1  # charged once, at the step that fell
    x = traj.states[:, 0]
    survived = fall[0] * traj.dt  # every step before the fall earned the survival reward
    assert traj.result.total_cost == pytest.approx(-(x[-1] - x[0]) - SURVIVAL_REWARD * survived + FALL_PENALTY)
    assert traj.result.steps == fall[0] + 1  # the rollout stops at the fall
    np.testing.assert_array_equal(traj.costs[fall[0] + 1 :], 0.0)  # nothing after the fall


def test_same_seed_same_walk() -> None:
    a = run_rollout(job(REFERENCE_GAIT, seed=4, duration=2.0))
    b = run_rollout(job(REFERENCE_GAIT, seed=4, duration=2.0))
    np.testing.assert_array_equal(a.states, b.states)
    assert a.result == b.result
