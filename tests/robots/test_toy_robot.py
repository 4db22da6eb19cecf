"""A robot joins the lab from one folder and one registry line: the toy pendulum of ``tests/robots/pendulum``
goes through the spec validator, the sim worker's rollout and a strategy, with no edit of the package."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from robots import cards
from robots.cards import RobotEntry, register_card, spec_from_data
from schemas.errors import SpecError
from schemas.messages import LearnJob, RolloutJob
from schemas.robots import CustomRobotConfig
from schemas.specs import ExperimentSpec, LinearPolicySpec, RandomPolicySpec, TrialSpec
from tests.robots.pendulum.card import PendulumConfig, card
from workers.learner.strategies import get_strategy
from workers.sim.rollout import run_rollout


@pytest.fixture(autouse=True)
def pendulum() -> Iterator[None]:
    register_card(RobotEntry("pendulum", PendulumConfig, card, "tests.robots.pendulum.robot:Pendulum"))  # the line
    yield
    cards.unregister_card("pendulum")


def spec(**over: Any) -> ExperimentSpec:
    data: dict[str, Any] = {"name": "toy", "robot": {"name": "pendulum", "length": 0.4},
                            "task": {"name": "swingup", "duration_s": 1.0},
                            "algorithm": {"kind": "random", "bounds": [[-1, 1]] * 2, "batch_size": 3},
                            "budget": {"max_trials": 6}}
    data.update(over)
    return spec_from_data(data)


def test_the_spec_validator_reads_the_toy_card() -> None:
    s = spec()
    assert isinstance(s.robot, CustomRobotConfig) and cards.robot_config(s.robot) == PendulumConfig(length=0.4)
    assert cards.card_for(s.robot).state_names == ("theta", "theta_dot")
    with pytest.raises(SpecError, match=r"task\.name: task 'balance' is not available on pendulum"):
        spec(task={"name": "balance"})
    with pytest.raises(SpecError, match="a linear policy on pendulum has 2 parameters"):
        spec(algorithm={"kind": "random", "bounds": [[-1, 1]] * 4})
    with pytest.raises(SpecError, match="pendulum has no track"):
        spec(task={"name": "swingup", "wall_x": -0.5})
    with pytest.raises(SpecError, match=r"robot\.length: Input should be greater than 0\.05"):
        spec(robot={"name": "pendulum", "length": 0.01})
    with pytest.raises(SpecError, match="'gait' needs the biped, not pendulum"):
        spec(algorithm={"kind": "random", "bounds": [[-1, 1]] * 8, "policy": "gait"})


def test_the_sim_worker_rolls_the_toy_out() -> None:
    s = spec()
    job = RolloutJob(experiment_id="toy", trial_index=0, robot=s.robot, task=s.task,
                     trial=TrialSpec(policy=LinearPolicySpec(weights=[[-2.0, -0.5]]), seed=4))
    traj = run_rollout(job)
    assert traj.result is not None and traj.result.failure_reason is None and traj.result.steps == 20
    assert traj.states.shape == (21, 2) and np.all(np.isfinite(traj.states))
    assert traj.actions.shape == (20, 1) and np.all(np.abs(traj.actions) <= 2.0)
    again = run_rollout(job.model_copy(update={"trial": TrialSpec(policy=RandomPolicySpec(), seed=4)}))
    assert again.result is not None and again.result.failure_reason is None
    np.testing.assert_array_equal(again.states[0], traj.states[0])  # the start comes from the seed, not the policy


@pytest.mark.parametrize("kind", ["random", "bo"])
def test_a_strategy_proposes_for_the_toy(kind: str) -> None:
    s = spec(algorithm={"kind": kind, "bounds": [[-1, 1]] * 2, "batch_size": 3})
    job = LearnJob(experiment_id="toy", iteration=0, spec=s, trials=[], parallelism=3, remaining_trials=6)
    proposal = get_strategy(kind).propose(job)
    assert proposal.trials
    for t in proposal.trials:
        assert isinstance(t.policy, LinearPolicySpec) and len(t.policy.weights) == 1 and len(t.policy.weights[0]) == 2
        assert all(-1.0 <= v <= 1.0 for v in t.policy.weights[0])
