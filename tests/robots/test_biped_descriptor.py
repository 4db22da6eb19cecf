"""The biped's behaviour descriptor: duty factors on hand-made contact logs, from MuJoCo contacts in a trial, its
box on the card, and the bounded optional field of the trial result that carries it."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

import workers.sim.gait  # noqa: F401  (registers the "gait" policy kind)
from robots.biped.card import DESCRIPTOR_HIGH, DESCRIPTOR_LOW, DESCRIPTOR_NAMES
from robots.biped.descriptor import contacts_from_heights, descriptor, duty_factors
from robots.biped.gait import REFERENCE_GAIT, GaitController
from robots.biped.model import FOOT_RADIUS
from robots.biped.robot import Biped
from robots.cards import card_for
from schemas.messages import RolloutJob, TrialResult
from schemas.robots import BipedConfig, CartPoleConfig, DescriptorCard
from schemas.specs import TaskConfig
from workers.sim.rollout import run_rollout


def test_duty_factors_of_hand_made_gaits() -> None:
    # walking with a limp: the left foot down 7 of 10 steps, the right 6, double support in between
    walk = np.array([[1, 1], [1, 0], [1, 0], [1, 0], [1, 1], [1, 1], [0, 1], [0, 1], [0, 1], [1, 0]], dtype=bool)
    np.testing.assert_allclose(duty_factors(walk), [0.7, 0.6])
    # running: flight phases, each foot down a quarter of the time
    run = np.tile(np.array([[1, 0], [0, 0], [0, 1], [0, 0]], dtype=bool), (5, 1))
    np.testing.assert_allclose(duty_factors(run), [0.25, 0.25])
    # hopping on the left leg, the right never down; standing: both always down
    assert descriptor(np.tile([True, False], (7, 1))) == [1.0, 0.0]
    assert descriptor(np.ones((3, 2), dtype=bool)) == [1.0, 1.0]
    assert descriptor(np.array([[1, 0], [0, 1]])) == [0.5, 0.5]  # 0/1 integers are flags too
    assert descriptor(np.zeros((0, 2), dtype=bool)) is None  # nothing simulated: no descriptor


@pytest.mark.parametrize("bad", [np.ones((4, 3), dtype=bool), np.ones(4, dtype=bool), np.zeros((0, 2)),
                                 np.full((3, 2), 0.5)])
def test_duty_factors_refuse_what_is_not_a_contact_log(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="contacts must be"):
        duty_factors(bad)


def test_contacts_from_foot_heights() -> None:
    heights = np.array([[0.0, 0.2], [0.004, -0.01], [0.006, 0.005], [0.3, 0.0051]])
    np.testing.assert_array_equal(contacts_from_heights(heights),
                                  [[True, False], [True, True], [False, True], [False, False]])
    np.testing.assert_array_equal(contacts_from_heights(heights, tolerance=0.0)[:, 0], [True, False, False, False])
    with pytest.raises(ValueError, match="must be"):
        contacts_from_heights(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match=r"\(T, 2\)"):
        contacts_from_heights(np.zeros((2, 1)))


def test_the_robot_logs_mujoco_contacts_of_the_feet_with_the_floor() -> None:
    robot = Biped(BipedConfig(), TaskConfig(name="walk", duration_s=3.0))
    s = robot.reset(np.random.default_rng(1))
    assert robot.descriptor() is None  # nothing simulated yet
    gait = GaitController(REFERENCE_GAIT, robot)
    bottoms = []
    for k in range(robot.steps):
        s, _, done = robot.step(gait.act(s, k))
        feet = robot.foot_positions()
        bottoms.append([feet["left"][1] - FOOT_RADIUS, feet["right"][1] - FOOT_RADIUS])
        if done:
            break
    log = robot.contact_log
    assert log.shape == (len(bottoms), 2) and log.any(axis=0).all() and not log.all(axis=0).any()
    # a MuJoCo contact of a foot sphere with the floor is the foot reaching (into) the floor
    np.testing.assert_array_equal(log, contacts_from_heights(np.array(bottoms), tolerance=1e-9))
    assert robot.descriptor() == pytest.approx(list(duty_factors(log)))
    robot.reset(np.random.default_rng(2))
    assert robot.contact_log.shape == (0, 2)  # a new trial starts a new log


def test_a_biped_trial_reports_its_descriptor_in_the_result() -> None:
    job = RolloutJob.model_validate(dict(
        experiment_id="e", trial_index=0, robot={"name": "biped"}, task=dict(name="walk", duration_s=3.0),
        trial=dict(policy=dict(kind="gait", params=list(REFERENCE_GAIT)), seed=5)))
    traj = run_rollout(job)
    d = traj.result.descriptor if traj.result is not None else None
    assert d is not None and len(d) == len(DESCRIPTOR_NAMES)
    assert all(lo <= v <= hi for v, lo, hi in zip(d, DESCRIPTOR_LOW, DESCRIPTOR_HIGH, strict=True))
    # the reference gait runs: flight phases, each foot down well under half the time
    assert 0.1 < d[0] < 0.45 and 0.1 < d[1] < 0.45


def test_the_card_names_the_descriptor_and_its_box() -> None:
    biped = card_for(BipedConfig())
    assert biped.descriptor is not None
    assert tuple(biped.descriptor.names) == DESCRIPTOR_NAMES == ("duty_left", "duty_right")
    assert tuple(biped.descriptor.low) == DESCRIPTOR_LOW and tuple(biped.descriptor.high) == DESCRIPTOR_HIGH
    assert card_for(BipedConfig(strength_knee_left=0.2)) == biped  # damage changes the physics, not the facts
    assert card_for(CartPoleConfig()).descriptor is None
    for names, low, high, expected in ((["a", "b"], [0.0], [1.0, 1.0], "one low and one high"),
                                       (["a", "a"], [0.0, 0.0], [1.0, 1.0], "unique"),
                                       (["a"], [1.0], [1.0], "below its high")):
        with pytest.raises(ValidationError, match=expected):
            DescriptorCard(names=names, low=low, high=high)


def test_the_result_field_is_optional_and_bounded() -> None:
    old = '{"total_cost": -1.5, "success": true, "steps": 10, "interaction_s": 0.2}'  # stored before it existed
    assert TrialResult.model_validate_json(old).descriptor is None
    base = dict(total_cost=0.0, success=False, steps=1, interaction_s=0.02)
    r = TrialResult(**base, descriptor=[0.25, 0.75])
    assert TrialResult.model_validate_json(r.model_dump_json()) == r
    for bad in ([float("nan"), 0.5], [2e6], [0.5] * 17):
        with pytest.raises(ValidationError, match="descriptor"):
            TrialResult(**base, descriptor=bad)
