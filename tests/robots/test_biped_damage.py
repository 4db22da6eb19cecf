"""Damage as biped configuration: validation, the undamaged model unchanged, and each damage's effect in MuJoCo."""

from __future__ import annotations

import hashlib

import mujoco
import numpy as np
import pytest
from pydantic import ValidationError

import workers.sim.gait  # noqa: F401  (registers the "gait" policy kind)
from robots.biped.gait import REFERENCE_GAIT, GaitController
from robots.biped.model import FOOT_RADIUS, HIP_RANGE, KNEE_MAX, biped_mjcf
from robots.biped.robot import Biped
from robots.biped.task import IDX
from schemas.errors import SpecError
from schemas.messages import RolloutJob
from schemas.robots import BIPED_JOINTS, HIP_LOCK_RANGE, KNEE_LOCK_RANGE, BipedConfig
from schemas.specs import TaskConfig, spec_from_data
from workers.recording import read_trial_mcap, write_trial_mcap
from workers.sim.rollout import run_rollout

#: sha256 of the default biped's MJCF before the damage fields existed (commit bb9efd6).
UNDAMAGED_MJCF_SHA256 = "7b1c234ec1d4f9ea33aa523257a58e5296cb09473247b39959e1f165e9f2ac5b"
#: Total cost of REFERENCE_GAIT for 4 s from seed 3 on the default biped, measured at commit bb9efd6.
UNDAMAGED_REFERENCE_COST = -12.37608901871024


def biped(duration: float = 2.0, **over: float) -> Biped:
    return Biped(BipedConfig(**over), TaskConfig(name="walk", duration_s=duration))


def gait_job(duration: float = 4.0, seed: int = 3, **over: float) -> RolloutJob:
    return RolloutJob.model_validate(dict(
        experiment_id="e", trial_index=0, robot=BipedConfig(**over).model_dump(),
        task=dict(name="walk", duration_s=duration),
        trial=dict(policy=dict(kind="gait", params=list(REFERENCE_GAIT)), seed=seed)))


def test_the_undamaged_biped_is_the_model_it_always_was() -> None:
    assert hashlib.sha256(biped_mjcf(BipedConfig()).encode()).hexdigest() == UNDAMAGED_MJCF_SHA256
    explicit = BipedConfig(strength_hip_left=1.0, strength_knee_right=1.0, extra_torso_mass=0.0)
    assert biped_mjcf(explicit) == biped_mjcf(BipedConfig())
    traj = run_rollout(gait_job())
    assert traj.result is not None and traj.result.steps == 200
    assert traj.result.total_cost == pytest.approx(UNDAMAGED_REFERENCE_COST, rel=1e-9)


def test_lock_ranges_are_the_joint_ranges() -> None:
    assert HIP_LOCK_RANGE == HIP_RANGE and KNEE_LOCK_RANGE == (0.0, KNEE_MAX)


@pytest.mark.parametrize(("over", "expected"), [
    ({"strength_knee_left": -0.1}, "greater than or equal to 0"),
    ({"strength_hip_right": 1.6}, "less than or equal to 1.5"),
    ({"strength_ankle_left": 0.5}, "the biped has no joint 'ankle_left'"),
    ({"lock_elbow_right": 0.1}, "the biped has no joint 'elbow_right'"),
    ({"shank_length_middle": 0.3}, "the biped has no side 'middle'"),
    ({"shank_length_left": 0.01}, "greater than 0.05"),
    ({"thigh_length_right": 2.5}, "less than or equal to 2"),
    ({"lock_knee_right": -0.1}, "greater than or equal to 0"),
    ({"lock_knee_right": 2.5}, "less than or equal to 2.4"),
    ({"lock_hip_left": 1.7}, "less than or equal to 1.6"),
    ({"extra_torso_mass": -1.0}, "greater than or equal to 0"),
    ({"strength_knee_left": float("nan")}, "finite"),
])
def test_invalid_damage_is_refused_with_the_field_named(over: dict[str, float], expected: str) -> None:
    with pytest.raises(ValidationError) as e:
        BipedConfig(**over)  # type: ignore[arg-type]
    assert expected in str(e.value)
    assert next(iter(over)) in str(e.value)


def base_spec(**extra: object) -> dict[str, object]:
    return {"name": "dmg", "robot": {"name": "biped"}, "task": {"name": "walk"},
            "algorithm": {"kind": "random", "policy": "gait", "bounds": [[0.0, 1.0]] * 8}, **extra}


def test_a_damage_is_a_robot_variant_and_bad_ones_are_refused() -> None:
    spec = spec_from_data(base_spec(robot_variants=[{}, {"strength_knee_left": 0.3}, {"lock_knee_right": 0.2},
                                                    {"shank_length_left": 0.3, "extra_torso_mass": 2.0}]))
    assert spec.robot_for(None) == BipedConfig()
    left = spec.robot_for(1)
    assert isinstance(left, BipedConfig) and left.strength("knee_left") == 0.3 and left.strength("hip_left") == 1.0
    locked = spec.robot_for(2)
    assert isinstance(locked, BipedConfig) and locked.locks() == {"knee_right": 0.2}
    short = spec.robot_for(3)
    assert isinstance(short, BipedConfig) and short.leg("left") == (0.4, 0.3) and short.leg("right") == (0.4, 0.4)
    for variant, expected in (({"strength_knee_left": 2.0}, "robot_variants[0].strength_knee_left"),
                              ({"strength_ankle": 0.5}, "unknown parameter 'strength_ankle'"),
                              ({"lock_knee_right": True}, "robot_variants.0.lock_knee_right"),
                              ({"lock_knee_right": 3.0}, "robot_variants[0].lock_knee_right")):
        with pytest.raises(SpecError, match=expected.replace("[", r"\[").replace("]", r"\]")):
            spec_from_data(base_spec(robot_variants=[variant]))


def test_a_weaker_motor_gives_less_torque_for_the_same_command() -> None:
    command = np.array([5.0, 10.0, -5.0, -10.0])
    forces = {}
    for name, over in (("intact", {}), ("weak", {"strength_knee_left": 0.3, "strength_hip_right": 0.0})):
        robot = biped(**over)
        robot.reset(np.random.default_rng(0))
        robot.step(command)
        dofs = [int(robot.model.joint(j).dofadr[0]) for j in BIPED_JOINTS]
        forces[name] = robot.data.qfrc_actuator[dofs].copy()
    np.testing.assert_allclose(forces["intact"], command, rtol=1e-12)
    np.testing.assert_allclose(forces["weak"], command * [1.0, 0.3, 0.0, 1.0], rtol=1e-12)
    # and the weak knee, driven alone from rest in the air, turns slower than the intact one
    turned = {}
    for name, over in (("intact", {}), ("weak", {"strength_knee_left": 0.3})):
        robot = biped(**over)
        robot.reset(np.random.default_rng(0))
        s = robot.state
        s[IDX["z"]] = 2.0
        s[7:] = 0.0
        robot.set_state(s)
        robot.step(np.array([0.0, 10.0, 0.0, 0.0]))
        turned[name] = robot.state[IDX["knee_left"]] - s[IDX["knee_left"]]
    assert 0.0 < turned["weak"] < 0.5 * turned["intact"]


def test_a_locked_joint_stays_where_it_is_locked() -> None:
    robot = biped(duration=2.0, lock_knee_right=0.3)
    assert robot.model.neq == 1
    s = robot.reset(np.random.default_rng(4))
    assert s[IDX["knee_right"]] == 0.3 and s[IDX["knee_right_dot"]] == 0.0
    gait = GaitController(REFERENCE_GAIT, robot)
    knees = []
    for k in range(robot.steps):
        action = gait.act(s, k)
        action[3] = 40.0 if k % 20 < 10 else -40.0  # the locked knee's motor pulls at full torque both ways
        s, _, done = robot.step(action)
        knees.append((s[IDX["knee_right"]], s[IDX["knee_left"]]))
        if done:
            break
    k = np.array(knees)
    assert len(k) > 20
    assert np.max(np.abs(k[:, 0] - 0.3)) < 0.002
    assert np.ptp(k[:, 1]) > 0.3  # the free knee moves


def test_a_shorter_shank_changes_that_legs_geometry() -> None:
    robot = biped(shank_length_left=0.3)
    m = robot.model
    np.testing.assert_allclose(m.site("foot_left").pos, [0, 0, -0.3])
    np.testing.assert_allclose(m.site("foot_right").pos, [0, 0, -0.4])
    s = np.zeros(14)
    s[IDX["z"]] = 1.5
    robot.set_state(s)
    feet = robot.foot_positions()
    np.testing.assert_allclose(feet["left"], [0.0, 0.8], atol=1e-12)
    np.testing.assert_allclose(feet["right"], [0.0, 0.7], atol=1e-12)
    for side, xz in robot.kinematic_feet(s).items():
        np.testing.assert_allclose(xz, feet[side], atol=1e-12)
    assert robot.leg_length == pytest.approx(0.75)
    robot.reset(np.random.default_rng(2))  # the start stands on the lower foot of the legs as built
    assert min(xz[1] for xz in robot.foot_positions().values()) == pytest.approx(FOOT_RADIUS, abs=1e-9)
    # the controller is not told: it still models both legs at shank_length
    assert GaitController(REFERENCE_GAIT, robot).shank == 0.4


def test_extra_torso_mass_adds_to_the_total_mass_only() -> None:
    intact, loaded = biped(), biped(extra_torso_mass=2.0)
    assert mujoco.mj_getTotalmass(intact.model) == pytest.approx(7.0)
    assert mujoco.mj_getTotalmass(loaded.model) == pytest.approx(9.0)
    np.testing.assert_allclose(loaded.model.body("torso").inertia, intact.model.body("torso").inertia)
    np.testing.assert_allclose(loaded.model.body("torso").ipos, intact.model.body("torso").ipos)


def test_damage_changes_the_trial_and_its_file_records_it() -> None:
    intact = run_rollout(gait_job(duration=3.0))
    job = gait_job(duration=3.0, strength_knee_left=0.3, lock_hip_right=0.1)
    damaged = run_rollout(job)
    assert intact.result is not None and damaged.result is not None
    np.testing.assert_array_equal(intact.states[0][[0, 2, 3, 4]], damaged.states[0][[0, 2, 3, 4]])  # paired starts
    assert damaged.result.total_cost != pytest.approx(intact.result.total_cost, abs=0.1)
    recorded = read_trial_mcap(write_trial_mcap(job, damaged))
    assert recorded.info is not None
    robot = recorded.info.robot
    assert isinstance(robot, BipedConfig)
    assert robot.strength_knee_left == 0.3 and robot.lock_hip_right == 0.1
    assert recorded.result is not None and recorded.result.descriptor == damaged.result.descriptor
