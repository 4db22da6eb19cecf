"""The PILCO strategy on in-memory learn jobs fed by real rollouts and their MCAP files."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pytest
import torch

from schemas.messages import LearnJob, Proposal, TrialRecord
from schemas.policy_params import RBFPolicyParams
from schemas.predictions import PolicyPrediction
from schemas.specs import ExperimentSpec, PilcoPolicySpec, RandomPolicySpec, TrialSpec
from tests.helpers.pilco_loop import Loop
from workers.algorithms.pilco.policies import LinearPolicy
from workers.learner.strategies import StrategyError, get_strategy
from workers.learner.strategies import dynamics as dynamics_module
from workers.learner.strategies import pilco as pilco_module

TIMING_KEYS = {"gp_seconds", "opt_seconds", "learn_seconds", "gp_hyp_seconds", "gp_inducing_seconds"}
STEPS = 10  # 1 s trials at dt = 0.1 s


def make_spec(seed: int = 0, **alg: Any) -> ExperimentSpec:
    algorithm = {"kind": "pilco", "n_basis": 6, "optimiser_iters": 4, "gp_iters": 15, "gp_restarts": 1} | alg
    return ExperimentSpec.model_validate({
        "name": "pilco-test", "robot": {"name": "cartpole", "pole_length": 0.6},
        "task": {"name": "swingup", "duration_s": STEPS * 0.1}, "algorithm": algorithm,
        "budget": {"max_trials": 10, "stop_on_success": True}, "seed": seed})


@pytest.fixture(autouse=True)
def _fresh_cache():
    dynamics_module.clear_trajectory_cache()
    yield
    dynamics_module.clear_trajectory_cache()


def stable(p: Proposal) -> dict[str, Any]:
    d = p.model_dump(mode="json")
    d["diagnostics"] = {k: v for k, v in d["diagnostics"].items() if k not in TIMING_KEYS}
    return d


def test_initial_job_proposes_the_random_trials() -> None:
    loop = Loop(make_spec(initial_random_trials=2))
    p = get_strategy("pilco").propose(loop.job())
    assert [type(t.policy) for t in p.trials] == [RandomPolicySpec, RandomPolicySpec]
    assert len({t.seed for t in p.trials}) == 2 and all(t.iteration == 0 for t in p.trials)
    assert Proposal.model_validate_json(p.model_dump_json()) == p


def test_learn_job_proposes_one_optimised_policy_with_predictions() -> None:
    loop = Loop(make_spec())
    loop.step()
    p = loop.step()
    assert len(p.trials) == 1 and p.iteration == 1
    assert isinstance(p.trials[0].policy, PilcoPolicySpec) and p.trials[0].policy.params.type == "rbf"
    assert re.fullmatch(r"pilco: J \d+\.\d -> \d+\.\d \(iteration 1, n=10\)", p.message), p.message
    assert p.expected_cost_before is not None and p.expected_cost_after is not None
    assert isinstance(p.predictions, PolicyPrediction)
    pred = p.predictions.model_dump()  # J after is what the shipped policy's predicted trajectory costs, per step
    assert sum(pred["expected_costs"]) == pytest.approx(p.expected_cost_after, rel=1e-9, abs=1e-12)
    assert len(pred["expected_costs"]) == STEPS and all(0.0 <= c <= 1.0 for c in pred["expected_costs"])
    means, covs, stds = (np.array(pred[k]) for k in ("means", "covs", "stds"))
    assert means.shape == (STEPS + 1, 4) and covs.shape == (STEPS + 1, 4, 4) and stds.shape == (STEPS + 1, 4)
    np.testing.assert_allclose(means[0], 0.0)
    np.testing.assert_allclose(covs[0], 0.01 * np.eye(4))
    np.testing.assert_allclose(stds, np.sqrt(np.einsum("tii->ti", covs)))
    assert len(pred["expected_costs"]) == STEPS and sum(pred["expected_costs"]) == pytest.approx(
        p.expected_cost_after)
    assert pred["dt"] == 0.1 and pred["state_names"] == ["x", "x_dot", "theta", "theta_dot"]
    d = p.diagnostics
    assert d["n_points"] == STEPS and d["n_trials_used"] == 1 and d["warm_start"] == 0
    assert {"gp_theta_log_ls_sin_theta", "gp_x_dot_log_sf", "gp_theta_dot_log_sn", "gp_mll"} <= set(d)
    assert all(math.isfinite(v) for v in d.values())
    assert d["learn_seconds"] >= d["gp_seconds"] > 0
    # JSON round trip (what the learner sends and the orchestrator stores)
    assert Proposal.model_validate_json(p.model_dump_json()) == p


def test_the_proposed_policy_runs_on_the_worker_and_is_warm_started_next(monkeypatch) -> None:
    loop = Loop(make_spec())
    loop.step()
    p1 = loop.step()  # runs the pilco trial through run_rollout / MCAP
    last = loop.trials[-1]
    assert last.result is not None and last.result.failure_reason is None and last.result.steps == STEPS
    starts: list[dict[str, Any]] = []
    real = pilco_module.optimise_policy

    def spy(policy, *args, **kwargs):
        starts.append(policy.to_dict())
        return real(policy, *args, **kwargs)

    monkeypatch.setattr(pilco_module, "optimise_policy", spy)
    p2 = loop.step()
    assert p2.diagnostics["warm_start"] == 1 and p2.diagnostics["n_points"] == 2 * STEPS
    assert starts == [p1.trials[0].policy.params.model_dump()]  # type: ignore[union-attr]
    assert p1.trials[0].policy != p2.trials[0].policy
    assert loop.data.fetches == [0, 1]  # each file fetched once, then served from the cache


def test_past_the_threshold_the_pseudo_inputs_are_optimised_and_reported(monkeypatch) -> None:
    loop = Loop(make_spec(initial_random_trials=2, sparse_threshold=12, inducing_iters=7))
    loop.step()
    budgets: list[int] = []
    real = dynamics_module.train_dynamics

    def spy(x, y, gen, config):
        budgets.append(config.inducing_iters)
        return real(x, y, gen, config)

    monkeypatch.setattr(dynamics_module, "train_dynamics", spy)
    d = loop.step().diagnostics
    assert budgets == [7] and d["gp_sparse"] == 1 and d["n_points"] == 2 * STEPS and d["gp_support"] == 12
    assert d["fitc_nlml_after"] < d["fitc_nlml_before"] and 2 <= d["fitc_evaluations"] <= 10
    assert d["fitc_failed"] == 0 and d["gp_seconds"] >= d["gp_hyp_seconds"] + d["gp_inducing_seconds"] > 0


def test_same_job_same_proposal() -> None:
    loop = Loop(make_spec(seed=5))
    loop.step()
    job = loop.job()
    a = get_strategy("pilco").propose(job, loop.data.accessor)
    dynamics_module.clear_trajectory_cache()
    b = get_strategy("pilco").propose(job, loop.data.accessor)
    assert stable(a) == stable(b)
    other = Loop(make_spec(seed=6))
    other.run([t.spec for t in job.trials])
    c = get_strategy("pilco").propose(other.job(), other.data.accessor)
    assert c.trials[0].seed != a.trials[0].seed


def test_linear_policy_config() -> None:
    loop = Loop(make_spec(policy="linear"))
    loop.step()
    p = loop.step()
    assert p.trials[0].policy.params.type == "linear"  # type: ignore[union-attr]
    assert loop.trials[-1].result is not None and loop.trials[-1].result.failure_reason is None


def test_failed_trials_are_left_out_and_random_trials_redone_when_nothing_is_usable() -> None:
    loop = Loop(make_spec())
    loop.step()
    ok = loop.trials[0]
    failed = TrialRecord(index=1, state="failed", spec=TrialSpec(policy=RandomPolicySpec(), seed=1),
                         failure_reason="worker lost")
    loop.trials.append(failed)
    p = loop.step()
    assert p.diagnostics["n_trials_used"] == 1 and 1 not in loop.data.fetches
    only_failed = LearnJob(experiment_id="x", iteration=1, spec=loop.spec, trials=[failed], remaining_trials=5)
    again = get_strategy("pilco").propose(only_failed, loop.data.accessor)
    assert [type(t.policy) for t in again.trials] == [RandomPolicySpec]
    assert ok.result is not None


def test_budget_spent_and_missing_data() -> None:
    loop = Loop(make_spec())
    loop.step()
    spent = loop.job().model_copy(update={"remaining_trials": 0})
    assert get_strategy("pilco").propose(spent).stop
    with pytest.raises(StrategyError, match="trial trajectories"):
        get_strategy("pilco").propose(loop.job(), None)


def arm_spec(seed: int = 0, **alg: Any) -> ExperimentSpec:
    algorithm = {"kind": "pilco", "n_basis": 6, "optimiser_iters": 6, "gp_iters": 20, "gp_restarts": 1} | alg
    return ExperimentSpec.model_validate({
        "name": "pilco-arm-test", "robot": {"name": "arm", "dt": 0.1, "target": [0.6, 0.4]},
        "task": {"name": "reach", "duration_s": 1.5, "cost_width": 0.25}, "algorithm": algorithm,
        "budget": {"max_trials": 10, "stop_on_success": True}, "seed": seed})


def test_arm_learn_job_predicts_with_the_hand_cost() -> None:
    """The arm's wiring: both joints are angles, two torques, the hand cost; learning itself is
    measured by ``benchmarks/pilco_arm.py`` (a token optimiser budget here)."""
    loop = Loop(arm_spec(seed=3))
    loop.step()  # the random trial
    p = loop.step()
    steps = 15
    assert isinstance(p.trials[0].policy, PilcoPolicySpec)
    params = p.trials[0].policy.params
    assert isinstance(params, RBFPolicyParams)
    assert params.angle_idx == [0, 1] and params.u_max == [2.0, 2.0] and len(params.centres[0]) == 6
    assert isinstance(p.predictions, PolicyPrediction)
    pred = p.predictions.model_dump()
    assert pred["state_names"] == ["q1", "q2", "q1_dot", "q2_dot"] and pred["dt"] == pytest.approx(0.1)
    assert np.array(pred["means"]).shape == (steps + 1, 4) and np.array(pred["covs"]).shape == (steps + 1, 4, 4)
    np.testing.assert_allclose(np.array(pred["covs"])[0], 0.05**2 * np.eye(4))
    assert {"gp_q1_log_ls_sin_q2", "gp_q2_dot_log_ls_elbow", "gp_mll"} <= set(p.diagnostics)
    assert p.expected_cost_before is not None and p.expected_cost_after is not None
    assert p.expected_cost_after < p.expected_cost_before
    # J is the hand cost summed over the horizon: each step's expected cost is in [0, 1]
    assert len(pred["expected_costs"]) == steps and all(0.0 <= c <= 1.0 for c in pred["expected_costs"])
    assert sum(pred["expected_costs"]) == pytest.approx(p.expected_cost_after)
    learned = loop.trials[-1]
    assert learned.result is not None and learned.result.failure_reason is None and learned.result.steps == steps


def test_pilco_refuses_a_robot_it_has_no_model_of() -> None:
    spec = ExperimentSpec.model_validate({
        "name": "pilco-biped", "robot": {"name": "biped"}, "task": {"name": "walk", "duration_s": 1.0},
        "algorithm": {"kind": "pilco"}, "budget": {"max_trials": 3}, "seed": 0})
    job = LearnJob(experiment_id="x", iteration=0, spec=spec, trials=[], remaining_trials=3)
    with pytest.raises(StrategyError, match=r"pilco plans on a cost model; task 'walk' of biped has none"):
        get_strategy("pilco").propose(job)


def _record(index: int, cost: float, success: bool = False, learned: bool = True) -> TrialRecord:
    from schemas.messages import TrialResult
    policy = (PilcoPolicySpec(params=LinearPolicy.initial(4, [10.0], angle_idx=[2]).to_params()) if learned
              else RandomPolicySpec())
    return TrialRecord(index=index, state="done", spec=TrialSpec(policy=policy, seed=index, iteration=index),
                       result=TrialResult(total_cost=cost, success=success, steps=30, interaction_s=3.0))


def test_stall_rule() -> None:
    stalled = pilco_module.stalled
    random_first = [_record(0, 30.0, learned=False)]
    # the last two learned trials failed and their best real cost is no better than before them
    flat = [*random_first, _record(1, 20.0), _record(2, 20.5), _record(3, 19.9)]
    assert stalled(flat, 2, 0.02)
    assert not stalled(flat, 0, 0.02)  # off
    assert not stalled(flat, 3, 0.02)  # needs a learned trial before the last three
    assert not stalled([*random_first, _record(1, 20.0), _record(2, 25.0), _record(3, 15.0)], 2, 0.02)  # improved
    assert not stalled([*random_first, _record(1, 20.0), _record(2, 21.0), _record(3, 20.0, success=True)], 2, 0.02)
    # the random trial is not a learned one
    assert not stalled([_record(0, 5.0, learned=False), _record(1, 20.0), _record(2, 20.0)], 2, 0.02)


def test_fresh_starts_screen_and_reinitialise_on_stall(monkeypatch) -> None:
    loop = Loop(make_spec(fresh_starts=2, screen_iters=2, stall_trials=1))
    loop.step()
    p1 = loop.step()
    assert p1.diagnostics["reinitialised"] == 0 and p1.diagnostics["screen_chosen"] in (0, 1, 2)
    calls: list[dict[str, Any]] = []
    real = pilco_module.optimise_policy

    def spy(policy, *args, **kwargs):
        calls.append(kwargs)
        return real(policy, *args, **kwargs)

    monkeypatch.setattr(pilco_module, "optimise_policy", spy)
    monkeypatch.setattr(pilco_module, "stalled", lambda trials, k, tol: True)
    # stalled trials, but the predicted J of the warm start still falls by more than stall_rel_tol: kept
    loop.spec = make_spec(fresh_starts=2, screen_iters=2, stall_trials=1, stall_rel_tol=0.0)
    job = loop.job()
    p2 = get_strategy("pilco").propose(job, loop.data.accessor)
    assert p2.diagnostics["reinitialised"] == 0 and [c["keep_start"] for c in calls] == [True]
    # and with a predicted gain below the tolerance: optimised again from the fresh starts alone
    loop.spec = make_spec(fresh_starts=2, screen_iters=2, stall_trials=1, stall_rel_tol=1.0)
    p3 = loop.step()
    assert p3.diagnostics["warm_start"] == 1 and p3.diagnostics["reinitialised"] == 1
    assert [c["keep_start"] for c in calls[1:]] == [True, False] and calls[2]["candidates"].shape[0] == 2
    assert p3.trials[0].policy.params != job.trials[-1].spec.policy.params  # type: ignore[union-attr]
    # the fresh policies are seeded per (seed, iteration): the same job gets the same ones
    monkeypatch.setattr(pilco_module, "stalled", lambda trials, k, tol: False)
    job = loop.job()
    get_strategy("pilco").propose(job, loop.data.accessor)
    get_strategy("pilco").propose(job, loop.data.accessor)
    assert [c["keep_start"] for c in calls[3:]] == [True, True]
    assert torch.equal(calls[3]["candidates"], calls[4]["candidates"])
    assert not torch.equal(calls[2]["candidates"], calls[3]["candidates"])


def test_stall_needs_fresh_starts() -> None:
    with pytest.raises(ValueError, match="set fresh_starts"):
        make_spec(stall_trials=2)
    assert make_spec().algorithm.fresh_starts == 0  # type: ignore[union-attr]
