"""Every method on any card: PILCO and GP-MPC take start, cost and constraints from a user robot's card (a start
from the environment's reset fitted to the trials' first states), BO and random search its linear layout, and a
task scored by the environment's reward is refused to the planners at submit with one line.

The trials here are fake (hand-made trajectories recorded as real trial files): what is tested is the
strategies' own logic, not a simulator.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch

from robots.cards import card_for, check_spec, spec_from_data
from schemas.errors import SpecError
from schemas.gpmpc import GPMPCPolicySpec, StateConstraint
from schemas.messages import LearnJob, RolloutJob, TrialRecord, TrialResult
from schemas.robots import ActionDim, DistanceSuccess, RobotCard, SaturatingCostCard, StateDim, TaskCard
from schemas.specs import ExperimentSpec, LinearPolicySpec, PilcoPolicySpec, RandomPolicySpec, TaskConfig, TrialSpec
from tests.helpers.pilco_loop import FakeData
from workers.algorithms.costs import ConstraintPenalty
from workers.learner.strategies import get_strategy
from workers.learner.strategies.dynamics import clear_trajectory_cache
from workers.recording import Trajectory, write_trial_mcap
from workers.robot_models import START_STD_FLOOR, saturating_cost, start_distribution, task_constraints, task_cost

HOLD = DistanceSuccess(radius=0.1, steps=1)
PUSH = [ActionDim(name="u", low=-1, high=1)]
#: Pendulum-v1 with its facts given and no moment fit of its reset (a spec not loaded by gplab, which draws one):
#: the planners fit the start to the trials' first states.
PENDULUM_GYM: dict[str, Any] = {
    "name": "gym", "env_id": "Pendulum-v1", "dt": 0.05, "frames": False,
    "states": [{"name": "cos_theta"}, {"name": "sin_theta"}, {"name": "theta_dot"}],
    "actions": [{"name": "torque", "low": -2.0, "high": 2.0}],
    "tasks": [{"name": "swingup", "start": "reset", "target": {"cos_theta": 1.0, "sin_theta": 0.0},
               "weights": {"cos_theta": 1.0, "sin_theta": 1.0}}]}
CONSTRAINED = {**PENDULUM_GYM, "tasks": [{
    "name": "swingup", "start": "reset", "target": {"cos_theta": 1.0, "sin_theta": 0.0},
    "weights": {"cos_theta": 1.0, "sin_theta": 1.0},
    "constraints": [{"coeffs": {"theta_dot": 1.0}, "upper": 6.0}, {"coeffs": {"theta_dot": -1.0}, "upper": 6.0}]}]}


def spec(robot: dict[str, Any], algorithm: dict[str, Any], duration_s: float = 0.5) -> ExperimentSpec:
    """The spec as a client that does not use gplab's loader sends it (no reset fit drawn), checked as at submit."""
    return check_spec(ExperimentSpec.model_validate({
        "name": "any", "robot": robot, "task": {"name": "swingup", "duration_s": duration_s},
        "algorithm": algorithm, "budget": {"max_trials": 6}, "seed": 3}))


def fake_trials(s: ExperimentSpec, n: int, data: FakeData) -> tuple[list[TrialRecord], np.ndarray]:
    """``n`` finished random trials of ``s`` whose states follow a made-up smooth map (first states drawn around
    a fixed point), recorded as trial files in ``data``; and the first states."""
    card = card_for(s.robot)
    steps, sdim, udim = s.task.steps(card.dt), card.state_dim, card.action_dim
    rng = np.random.default_rng(11)
    trials, firsts = [], []
    for i in range(n):
        x = np.empty((steps + 1, sdim))
        x[0] = np.linspace(0.3, -0.2, sdim) + 0.05 * rng.standard_normal(sdim)
        u = rng.uniform(card.action_low, card.action_high, (steps, udim))
        for k in range(steps):
            x[k + 1] = 0.95 * x[k] + 0.1 * np.tanh(x[k][::-1]) + 0.05 * u[k].sum()
        ts = TrialSpec(policy=RandomPolicySpec(), seed=i, iteration=0)
        result = TrialResult(total_cost=float(steps), success=False, steps=steps, interaction_s=steps * card.dt)
        traj = Trajectory(states=x, actions=u, costs=np.ones(steps), times=np.arange(steps + 1) * card.dt,
                          result=result, dt=card.dt, state_names=card.state_names)
        job = RolloutJob(experiment_id="any", trial_index=i, robot=s.robot, task=s.task, trial=ts)
        data.files[i] = write_trial_mcap(job, traj)
        trials.append(TrialRecord(index=i, state="done", spec=ts, result=result))
        firsts.append(x[0])
    return trials, np.array(firsts)


def learn(s: ExperimentSpec, n: int = 2) -> tuple[Any, np.ndarray]:
    clear_trajectory_cache()  # the files of experiment "any" differ from test to test
    data = FakeData()
    trials, firsts = fake_trials(s, n, data)
    job = LearnJob(experiment_id="any", iteration=1, spec=s, trials=trials, remaining_trials=4)
    return get_strategy(s.algorithm.kind).propose(job, data.accessor), firsts


def test_a_reset_start_is_fitted_to_the_first_states() -> None:
    card = RobotCard(name="toy", states=[StateDim(name="a", angle=True), StateDim(name="v")], actions=PUSH,
                     dt=0.1, tasks=[TaskCard(name="t", start=None, success=HOLD)])
    firsts = np.array([[math.pi - 0.1, 1.0], [-math.pi + 0.1, 1.0], [math.pi, 1.0]])  # around pi, across the wrap
    m0, s0 = start_distribution(card, "t", firsts)
    assert abs(abs(float(m0[0])) - math.pi) < 1e-12 and float(m0[1]) == 1.0
    np.testing.assert_allclose(s0.numpy(), np.diag([(0.01 + 0.01) / 3, START_STD_FLOOR**2]), rtol=1e-12)
    _, s1 = start_distribution(card, "t", firsts[:1])
    np.testing.assert_allclose(s1.numpy(), START_STD_FLOOR**2 * np.eye(2))  # one trial: the floor
    with pytest.raises(ValueError, match=r"starts from the environment's reset: fitting its start needs the \(N, 2\)"):
        start_distribution(card, "t", [])


def test_pilco_pays_for_each_of_the_cards_constraints() -> None:
    card = card_for(spec(CONSTRAINED, {"kind": "pilco"}).robot)
    task = TaskConfig(name="swingup", duration_s=0.5)
    rows = task_constraints(card, task)
    assert [(c.coeffs, c.upper) for c in rows] == [([0.0, 0.0, 1.0], 6.0), ([0.0, 0.0, -1.0], 6.0)]
    cost = task_cost(card, task, 0.25, wall_penalty=2.0)
    assert isinstance(cost, ConstraintPenalty) and isinstance(cost.base, ConstraintPenalty)
    m = torch.tensor([0.2, 0.1, 5.0], dtype=torch.float64)
    s = torch.diag(torch.tensor([0.01, 0.01, 4.0], dtype=torch.float64))
    phi = [0.5 * math.erfc(-(5.0 - 6.0) / math.sqrt(2 * 4.0)), 0.5 * math.erfc(-(-5.0 - 6.0) / math.sqrt(2 * 4.0))]
    base = saturating_cost(card, "swingup", 0.25).expected(m, s)
    assert float(cost.expected(m, s)) == pytest.approx(float(base) + 2.0 * sum(phi), rel=1e-12)
    assert not isinstance(task_cost(card, task, 0.25), ConstraintPenalty)  # no penalty asked: the plain cost


def test_pilco_plans_a_gym_card_from_the_fitted_reset_start() -> None:
    s = spec(PENDULUM_GYM, {"kind": "pilco", "n_basis": 3, "optimiser_iters": 2, "gp_iters": 5, "gp_restarts": 1})
    assert card_for(s.robot).task("swingup").start is None
    p, firsts = learn(s, 3)
    (trial,) = p.trials
    assert isinstance(trial.policy, PilcoPolicySpec)
    np.testing.assert_allclose(p.predictions.means[0], firsts.mean(axis=0), rtol=0, atol=1e-12)
    var = np.maximum(firsts.var(axis=0), START_STD_FLOOR**2)
    np.testing.assert_allclose(np.array(p.predictions.covs[0]), np.diag(var), rtol=1e-9, atol=1e-15)


def test_gpmpc_plans_under_the_cards_constraints_and_the_specs() -> None:
    mine = {"coeffs": [1.0, 0.0, 0.0], "upper": 1.0}
    s = spec(CONSTRAINED, {"kind": "gpmpc", "horizon": 3, "gp_iters": 5, "gp_restarts": 1, "max_iters": 3,
                           "guide_iters": 0, "constraints": [mine]})
    p, firsts = learn(s)
    (trial,) = p.trials
    assert isinstance(trial.policy, GPMPCPolicySpec)
    assert trial.policy.constraints == [StateConstraint(**mine), StateConstraint(coeffs=[0.0, 0.0, 1.0], upper=6.0),
                                        StateConstraint(coeffs=[0.0, 0.0, -1.0], upper=6.0)]
    np.testing.assert_allclose(p.predictions.means[0], firsts.mean(axis=0), rtol=0, atol=1e-12)


REWARD = {"name": "gym", "env_id": "Pendulum-v1", "dt": 0.05,
          "states": [{"name": "cos_theta"}, {"name": "sin_theta"}, {"name": "theta_dot"}],
          "actions": [{"name": "torque", "low": -2.0, "high": 2.0}],
          "tasks": [{"name": "swingup", "start": "reset", "cost": "reward"}]}


@pytest.mark.parametrize("kind", ["pilco", "gpmpc"])
def test_a_reward_task_is_refused_to_the_planners_at_submit(kind: str) -> None:
    with pytest.raises(SpecError) as e:
        spec(REWARD, {"kind": kind})
    assert (f"algorithm.kind: {kind} plans on a cost model; task 'swingup' of gym_Pendulum_v1 has none (its trials "
            "are scored by the environment's reward (cost: reward)): use bo or random, which need only a trial's "
            "return") in str(e.value).splitlines()


@pytest.mark.parametrize("kind", ["bo", "random"])
def test_bo_and_random_search_run_a_reward_task_on_the_cards_linear_layout(kind: str) -> None:
    s = spec(REWARD, {"kind": kind, "bounds": [[-2, 2]] * 3, "batch_size": 2})
    job = LearnJob(experiment_id="any", iteration=0, spec=s, trials=[], parallelism=2, remaining_trials=6)
    proposal = get_strategy(kind).propose(job)
    assert proposal.trials
    for t in proposal.trials:
        assert isinstance(t.policy, LinearPolicySpec) and np.shape(t.policy.weights) == (1, 3)
        assert all(-2.0 <= v <= 2.0 for v in t.policy.weights[0])
    with pytest.raises(SpecError, match="a linear policy on gym has 3 parameters"):
        spec(REWARD, {"kind": kind, "bounds": [[-2, 2]] * 4})


def test_a_card_start_is_used_as_it_is() -> None:
    card = RobotCard(name="toy", states=[StateDim(name="a")], actions=PUSH, dt=0.1, tasks=[TaskCard(
        name="t", start={"mean": {"a": 0.5}, "std": {"a": 0.2}},
        cost=SaturatingCostCard(angles=[], task_map=[[1.0]], target=[0.0]), success=HOLD)])
    m0, s0 = start_distribution(card, "t", [[9.0]])  # the trials' first states do not matter
    assert m0.tolist() == [0.5] and float(s0[0, 0]) == pytest.approx(0.04, rel=1e-12)


def test_gpmpc_meta_is_refused_a_reset_start_at_submit() -> None:
    with pytest.raises(SpecError, match=r"algorithm\.kind: gpmpc_meta plans every configuration from the card's "
                                        r"start; task 'swingup' of gym_Pendulum_v1 starts from the environment's "
                                        r"reset"):
        spec(PENDULUM_GYM, {"kind": "gpmpc_meta"})


@pytest.mark.parametrize("algorithm", [
    {"kind": "pilco", "n_basis": 3, "optimiser_iters": 2, "gp_iters": 5, "gp_restarts": 1},
    {"kind": "gpmpc", "horizon": 3, "gp_iters": 5, "gp_restarts": 1, "max_iters": 3, "guide_iters": 0},
])
def test_the_planners_propose_for_an_mjcf_card_from_its_gaussian_start(algorithm: dict[str, Any]) -> None:
    s = spec({"name": "mjcf"}, algorithm)  # the embedded pendulum: hinge, hinge_dot; swing-up from hanging
    p, _ = learn(s)
    (trial,) = p.trials
    assert isinstance(trial.policy, PilcoPolicySpec | GPMPCPolicySpec)
    assert p.predictions.state_names == ["hinge", "hinge_dot"]
    np.testing.assert_array_equal(p.predictions.means[0], [0.0, 0.0])  # the card's start, not the trials'
    np.testing.assert_allclose(np.array(p.predictions.covs[0]), np.diag([0.01, 0.01]), rtol=1e-12)
    bo = spec({"name": "mjcf"}, {"kind": "bo", "bounds": [[-3, 3]] * 2, "batch_size": 2})
    job = LearnJob(experiment_id="any", iteration=0, spec=bo, trials=[], parallelism=2, remaining_trials=6)
    proposed = get_strategy("bo").propose(job).trials
    assert proposed and all(isinstance(t.policy, LinearPolicySpec) and np.shape(t.policy.weights) == (1, 2)
                            for t in proposed)


def test_a_loaded_gym_spec_plans_from_the_moment_fit_of_its_reset() -> None:
    s = spec_from_data({"name": "any", "robot": {**PENDULUM_GYM, "frames": None},
                        "task": {"name": "swingup", "duration_s": 0.5}, "budget": {"max_trials": 6}, "seed": 3,
                        "algorithm": {"kind": "pilco", "n_basis": 3, "optimiser_iters": 2, "gp_iters": 5,
                                      "gp_restarts": 1}})
    start = card_for(s.robot).task("swingup").start
    assert start is not None and start.std["theta_dot"] == pytest.approx((1 / 3) ** 0.5, abs=0.05)
    p, _ = learn(s, 3)
    m0 = card_for(s.robot).start_vectors("swingup")
    assert m0 is not None
    np.testing.assert_allclose(p.predictions.means[0], m0[0], rtol=0, atol=1e-12)  # not the trials' first states
