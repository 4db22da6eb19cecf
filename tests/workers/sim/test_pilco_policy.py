"""The ``pilco`` policy kind: the worker runs the very policy the learner optimised."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robots.cartpole.robot import CartPole
from schemas.errors import SpecError
from schemas.messages import RolloutJob
from schemas.robots import CartPoleConfig
from schemas.specs import PilcoPolicySpec, TaskConfig, TrialSpec
from workers.algorithms.pilco.policies import LinearPolicy, RBFPolicy, policy_from_params
from workers.recording import read_trial_mcap, write_trial_mcap
from workers.sim.policies import build_policy, policy_kinds
from workers.sim.rollout import run_rollout

DT = torch.float64
ROBOT = CartPoleConfig(pole_length=0.6)
TASK = TaskConfig(name="swingup", duration_s=2.0)


def rbf_policy(seed: int = 0, n_basis: int = 12) -> RBFPolicy:
    g = torch.Generator().manual_seed(seed)
    m0, s0 = torch.zeros(4, dtype=DT), torch.diag(torch.tensor([0.5, 1.0, 1.5, 2.0], dtype=DT) ** 2)
    return RBFPolicy.initial(m0, s0, [10.0], n_basis, g, angle_idx=[2], lengthscales=0.8, target_scale=1.0)


def linear_policy() -> LinearPolicy:
    w = torch.tensor([[0.3, -0.2, 0.1, 0.7, -0.4]], dtype=DT)
    return LinearPolicy(4, [2], [10.0], w, torch.tensor([0.05], dtype=DT))


@pytest.fixture
def robot() -> CartPole:
    return CartPole(ROBOT, TASK)


def rollout(policy: RBFPolicy | LinearPolicy, seed: int = 7) -> tuple[RolloutJob, np.ndarray, np.ndarray]:
    """Run a real rollout with the policy shipped as JSON (as over the bus); states and actions read
    back from the trial's MCAP file."""
    trial = TrialSpec(policy=PilcoPolicySpec(params=policy.to_dict()), seed=seed)
    trial = TrialSpec.model_validate_json(trial.model_dump_json())
    job = RolloutJob(experiment_id="pilco-policy", trial_index=0, robot=ROBOT, task=TASK, trial=trial)
    traj = run_rollout(job)
    assert traj.result.failure_reason is None
    back = read_trial_mcap(write_trial_mcap(job, traj))
    np.testing.assert_array_equal(back.trajectory.states, traj.states)
    return job, back.trajectory.states, back.trajectory.actions


def test_pilco_is_registered() -> None:
    assert "pilco" in policy_kinds()


@pytest.mark.parametrize("make", [rbf_policy, linear_policy], ids=["rbf", "linear"])
def test_learner_and_worker_agree_on_a_real_rollout(make) -> None:
    policy = make()
    _, states, actions = rollout(policy)
    assert states.shape == (21, 4) and actions.shape == (20, 1)
    assert np.abs(actions).max() > 1.0  # the policy really acts; the comparison is not trivially zero
    assert np.abs(actions).max() <= 10.0
    learner = policy.act(torch.as_tensor(states[:-1], dtype=DT)).numpy()
    np.testing.assert_allclose(actions, learner, rtol=0, atol=1e-10)
    # state by state, as the worker calls it
    worker = build_policy(PilcoPolicySpec(params=policy.to_dict()), CartPole(ROBOT, TASK), np.random.default_rng(0))
    for k, s in enumerate(states[:-1]):
        u = worker.act(s.copy(), k)
        assert u.dtype == np.float64 and u.shape == (1,)
        assert abs(float(u[0]) - float(policy.act(torch.as_tensor(s, dtype=DT))[0])) <= 1e-10


def test_same_seed_same_trajectory() -> None:
    policy = rbf_policy(3)
    _, a, _ = rollout(policy, seed=11)
    _, b, _ = rollout(policy, seed=11)
    np.testing.assert_array_equal(a, b)


def _rbf_params(**over: object) -> dict[str, object]:
    return rbf_policy().to_dict() | over


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"type": "rbf"}, "lacks keys"),
        (_rbf_params(centres=[[0.0, 1.0]]), "centres must have shape"),
        (_rbf_params(state_dim=3), "state_dim|shape"),
        (_rbf_params(angle_idx=[1]), "angles"),
        (_rbf_params(u_max=[10.0, 10.0]), "actions|shape"),
        (_rbf_params(u_max=[-1.0]), "u_max"),
        (_rbf_params(targets=[[math.nan]] * 12), "finite"),
        (_rbf_params(log_lengthscales="wide"), "invalid"),
        (linear_policy().to_dict() | {"W": [[1.0, 2.0]]}, "W must have shape"),
    ],
)
def test_bad_params_are_refused_with_a_clear_error(robot: CartPole, params: dict[str, object], match: str) -> None:
    with pytest.raises((SpecError, ValueError), match=match):  # NaN: refused by the spec itself
        build_policy(PilcoPolicySpec(params=params), robot, np.random.default_rng(0))


def test_singular_rbf_is_refused_before_the_trial(robot: CartPole) -> None:
    params = _rbf_params(centres=[[0.0] * 5] * 12, log_noise_std=[-400.0])
    with pytest.raises(SpecError, match="pilco policy"):
        build_policy(PilcoPolicySpec(params=params), robot, np.random.default_rng(0))


@pytest.mark.parametrize("make", [rbf_policy, linear_policy])
def test_the_typed_params_rebuild_the_same_policy(make) -> None:  # type: ignore[no-untyped-def]
    policy = make()
    params = policy.to_params()
    assert params.model_dump() == policy.to_dict()  # the typed form's JSON is the dict form, key for key
    back = policy_from_params(params)
    x = torch.tensor([[0.1, -0.2, 3.0, 0.5], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    assert type(back) is type(policy) and torch.equal(back.act(x), policy.act(x))
    assert torch.equal(back.to_flat(), policy.to_flat())
