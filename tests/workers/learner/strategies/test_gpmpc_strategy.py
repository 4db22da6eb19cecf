"""The GP-MPC strategy on in-memory learn jobs fed by real rollouts, and its model running on the worker."""

from __future__ import annotations

import base64
import hashlib
import math
from typing import Any

import numpy as np
import pytest
import torch

from schemas.errors import SpecError
from schemas.gpmpc import GPMPCPolicySpec
from schemas.messages import LearnJob, Proposal, RolloutJob, TrialRecord
from schemas.predictions import FirstPlan
from schemas.robots import ArmConfig
from schemas.specs import ExperimentSpec, RandomPolicySpec, TaskConfig
from tests.helpers.pilco_loop import FakeData
from workers.algorithms.gp.dynamics import GPDynamics, build_training_data
from workers.algorithms.gp.online import gaussian_nlpd, one_step_nlpd
from workers.learner.strategies import StrategyError, TrialData, get_strategy
from workers.learner.strategies import dynamics as dynamics_module
from workers.model_artifacts import model_from_bytes
from workers.recording import read_trial_mcap, write_trial_mcap
from workers.sim.policies import PolicyContext
from workers.sim.rollout import run_rollout

STEPS = 10  # 1 s trials at dt = 0.1 s


def make_spec(seed: int = 0, wall_x: float | None = -0.7, **alg: Any) -> ExperimentSpec:
    algorithm = {"kind": "gpmpc", "horizon": 5, "horizon_mode": "to_end", "sparse_points": 20, "gp_iters": 15,
                 "gp_restarts": 1, "max_iters": 3} | alg
    return ExperimentSpec.model_validate({
        "name": "gpmpc-test", "robot": {"name": "cartpole", "pole_length": 0.5, "noise_std": 0.01},
        "task": {"name": "swingup", "duration_s": STEPS * 0.1, "wall_x": wall_x}, "algorithm": algorithm,
        "budget": {"max_trials": 10}, "seed": seed})


class Loop:
    """Plays the orchestrator: proposals become real rollouts (the worker's code) with their MCAP files."""

    def __init__(self, spec: ExperimentSpec) -> None:
        self.spec, self.trials, self.data, self.iteration = spec, [], FakeData(), 0
        self.models: dict[int, bytes] = {}

    def job(self) -> LearnJob:
        return LearnJob(experiment_id="exp-gpmpc", iteration=self.iteration, spec=self.spec, trials=list(self.trials),
                        remaining_trials=self.spec.budget.max_trials - len(self.trials))

    def step(self) -> Proposal:
        p = get_strategy("gpmpc").propose(self.job(), self.data.accessor)
        if p.model_b64 is not None:  # what the orchestrator stores and the worker fetches
            self.models[p.iteration] = base64.b64decode(p.model_b64)
        for ts in p.trials:
            idx = len(self.trials)
            job = RolloutJob(experiment_id="exp-gpmpc", trial_index=idx, robot=self.spec.robot, task=self.spec.task,
                             trial=ts)
            model = self.models[ts.policy.model.iteration] if isinstance(ts.policy, GPMPCPolicySpec) else None
            traj = run_rollout(job, context=PolicyContext(model=model))
            self.data.files[idx] = write_trial_mcap(job, traj)
            self.trials.append(TrialRecord(index=idx, state="done", spec=ts, result=traj.result))
        self.iteration += 1
        return p


@pytest.fixture(autouse=True)
def _fresh_cache():
    dynamics_module.clear_trajectory_cache()
    yield
    dynamics_module.clear_trajectory_cache()


def test_first_a_random_trial_then_a_model_the_worker_plans_with() -> None:
    loop = Loop(make_spec())
    p0 = loop.step()
    assert [type(t.policy) for t in p0.trials] == [RandomPolicySpec] and p0.model_b64 is None
    p1 = loop.step()
    (trial,) = p1.trials
    spec = trial.policy
    assert isinstance(spec, GPMPCPolicySpec) and spec.horizon == 5 and spec.mode == "chance"
    assert [c.model_dump() for c in spec.constraints] == [{"coeffs": [-1.0, 0.0, 0.0, 0.0], "upper": 0.7}]  # the wall
    blob = loop.models[1]
    assert spec.model.iteration == 1 and spec.model.sha256 == hashlib.sha256(blob).hexdigest()
    art = model_from_bytes(blob, spec.model)
    assert art.state_dim == 4 and art.angle_idx == (2,) and art.dynamics.inputs.shape == (STEPS, 6)
    # the first plan from the start distribution, for the report and the viewer: the worker's first step, which
    # plans to the end of the trial (horizon_mode to_end: max(horizon, T) = T steps at t = 0)
    assert spec.horizon_mode == "to_end" and spec.rti and p1.diagnostics["horizon_steps"] == STEPS
    pred = p1.predictions
    assert isinstance(pred, FirstPlan) and pred.kind == "gpmpc-first-plan"
    assert np.array(pred.means).shape == (STEPS + 1, 4)
    assert np.array(pred.controls).shape == (STEPS, 1) and np.all(np.abs(pred.controls) <= 10.0)
    assert p1.expected_cost_after == pytest.approx(sum(pred.expected_costs))
    # the learner's plan of the whole trial guides the worker's warm starts; the first plan starts from it
    guide = np.array(spec.guide)
    assert guide.shape == (STEPS, 1) and np.all(np.abs(guide) <= 10.0)
    d = p1.diagnostics
    assert d["guide_feasible"] in (0.0, 1.0) and d["guide_expected_cost"] >= 0
    assert d["n_points"] == STEPS and d["model_bytes"] == len(blob) and all(math.isfinite(v) for v in d.values())
    # the worker ran it: every step planned, within the bounds, reported in the trial file
    back = read_trial_mcap(loop.data.files[1]).trajectory
    r = loop.trials[1].result
    assert r is not None and r.failure_reason is None and back.step_info is not None
    assert len(back.step_info) == r.steps and all(info["plan_ms"] > 0 for info in back.step_info)
    assert {"expected_cost", "feasible", "iterations", "latency_ms", "compute_ms", "horizon", "rti"} <= set(
        back.step_info[0])
    # to the end of the trial: H_t = max(5, T - t); real-time iteration: every step's control from the feedback QP
    assert [info["horizon"] for info in back.step_info] == [max(5, STEPS - t) for t in range(r.steps)]
    assert all(info["rti"] == 1.0 for info in back.step_info)
    assert all(info["prepare_ms"] > 0 and info["compute_ms"] >= info["latency_ms"] for info in back.step_info)
    assert np.all(np.abs(back.actions) <= 10.0 + 1e-12)
    # the proposal is what travels: JSON round trip
    assert Proposal.model_validate_json(p1.model_dump_json()) == p1


def test_the_same_job_gets_the_same_proposal() -> None:
    loop = Loop(make_spec(seed=3))
    loop.step()
    a = get_strategy("gpmpc").propose(loop.job(), loop.data.accessor)
    b = get_strategy("gpmpc").propose(loop.job(), loop.data.accessor)
    assert a.model_b64 == b.model_b64 and a.trials == b.trials


def test_a_bad_or_foreign_model_fails_the_trial_with_a_reason() -> None:
    loop = Loop(make_spec())
    loop.step()
    p = loop.step()
    ts = p.trials[0]
    job = RolloutJob(experiment_id="e", trial_index=9, robot=loop.spec.robot, task=loop.spec.task, trial=ts)
    blob = loop.models[1]
    with pytest.raises(SpecError, match="not the one the trial names"):
        run_rollout(job, context=PolicyContext(model=blob[:-1] + bytes([blob[-1] ^ 1])))
    with pytest.raises(SpecError, match="needs its model artifact"):
        run_rollout(job)
    arm = RolloutJob(experiment_id="e", trial_index=9, robot=ArmConfig(), task=TaskConfig(name="reach"), trial=ts)
    with pytest.raises(SpecError, match="states with angles"):
        run_rollout(arm, context=PolicyContext(model=blob))


def test_no_wall_no_constraint_and_mode_none_drops_it() -> None:
    loop = Loop(make_spec(wall_x=None))
    loop.step()
    assert loop.step().trials[0].policy.constraints == []  # type: ignore[union-attr]
    loop2 = Loop(make_spec(constraint_mode="none"))
    loop2.step()
    spec = loop2.step().trials[0].policy
    assert isinstance(spec, GPMPCPolicySpec) and spec.mode == "none" and len(spec.constraints) == 1


def test_a_task_without_a_cost_model_is_refused() -> None:
    spec = ExperimentSpec.model_validate({"name": "b", "robot": {"name": "biped"}, "task": {"name": "walk"},
                                          "algorithm": {"kind": "gpmpc"}})
    job = LearnJob(experiment_id="e", iteration=0, spec=spec, trials=[], remaining_trials=3)
    with pytest.raises(StrategyError, match=r"^gpmpc plans on a cost model; task 'walk' of biped has none"):
        get_strategy("gpmpc").propose(job)


def test_guide_off_and_a_bad_guide_refused() -> None:
    loop = Loop(make_spec(guide_iters=0))
    loop.step()
    p = loop.step()
    assert p.trials[0].policy.guide is None and "guide_feasible" not in p.diagnostics  # type: ignore[union-attr]
    spec = p.trials[0].policy.model_dump()  # type: ignore[union-attr]
    for bad in ([], [[1.0], [1.0, 2.0]], [[]]):
        with pytest.raises(ValueError, match="T x U matrix"):
            GPMPCPolicySpec.model_validate(spec | {"guide": bad})
    with pytest.raises(ValueError, match="finite"):
        GPMPCPolicySpec.model_validate(spec | {"guide": [[float("nan")]]})
    # a guide with the wrong number of controls fails the trial with a reason
    ts = p.trials[0].model_copy(update={"policy": GPMPCPolicySpec.model_validate(spec | {"guide": [[1.0, 2.0]]})})
    job = RolloutJob(experiment_id="e", trial_index=9, robot=loop.spec.robot, task=loop.spec.task, trial=ts)
    with pytest.raises(SpecError, match="controls per step"):
        run_rollout(job, context=PolicyContext(model=loop.models[1]))


def test_held_out_nlpd_of_the_model_the_newest_trial_planned_with() -> None:
    loop = Loop(make_spec(seed=2))
    loop.step()
    p1 = loop.step()  # the newest trial was random: nothing to score yet
    assert "model_nlpd_heldout" not in p1.diagnostics
    assert p1.diagnostics["model_points"] == STEPS and p1.diagnostics["model_sparse"] == 0.0
    loop.step()  # trial 2 plans with this proposal's model (iteration 2, on trials 0 and 1)
    fetched: list[int] = []

    def fetch_model(experiment_id: str, iteration: int) -> bytes:
        assert experiment_id == "exp-gpmpc"
        fetched.append(iteration)
        return loop.models[iteration]

    with_models = TrialData(fetch=loop.data.fetch, fetch_model=fetch_model)
    d = get_strategy("gpmpc").propose(loop.job(), with_models).diagnostics
    assert fetched == [2] and d["model_nlpd_source"] == 1.0 and d["model_nlpd_trial"] == 2.0
    # the reference: trial 2's transitions, each predicted by its model refitted on the trial's earlier ones
    shipped = model_from_bytes(loop.models[2]).dynamics
    assert isinstance(shipped, GPDynamics) and d["model_nlpd_points"] == shipped.inputs.shape[0]
    traj = read_trial_mcap(loop.data.files[2]).trajectory
    x, y = build_training_data(torch.as_tensor(np.asarray(traj.states)[: len(traj.actions) + 1]),
                               torch.as_tensor(np.asarray(traj.actions)), (2,))
    ref = []
    for t in range(x.shape[0]):
        seen = GPDynamics.from_data(torch.cat([shipped.inputs, x[:t]]), torch.cat([shipped.targets, y[:t]]),
                                    shipped.log_hyp)
        mu, var = seen.predict(x[t : t + 1])
        ref.append(float(gaussian_nlpd(mu, var + torch.exp(2 * shipped.log_hyp[-1]), y[t : t + 1]).mean()))
    assert d["model_nlpd_heldout"] == pytest.approx(sum(ref) / len(ref), abs=1e-9)
    static = float(one_step_nlpd(shipped, x, y).mean())
    assert d["model_nlpd_static"] == pytest.approx(static, abs=1e-9)
    assert d["model_nlpd_static"] != d["model_nlpd_heldout"]
    assert d["model_points"] == d["model_nlpd_points"] + x.shape[0]
    assert d["model_sparse"] == float(d["model_points"] > 20) and d["model_nlpd_sparse"] == 0.0  # sparse_points 20
    # without a model fetcher: the refit-free stand-in (this fit's hyperparameters on the earlier data)
    stand_in = get_strategy("gpmpc").propose(loop.job(), loop.data.accessor).diagnostics
    assert stand_in["model_nlpd_source"] == 0.0 and math.isfinite(stand_in["model_nlpd_heldout"])
    assert stand_in["model_nlpd_points"] == shipped.inputs.shape[0]
    assert stand_in["model_nlpd_heldout"] != d["model_nlpd_heldout"]


def test_the_quadratic_cost_is_planned_by_the_learner_and_the_worker() -> None:
    from robots.cards import card_for
    from robots.registry import make_robot
    from workers.algorithms.costs import QuadraticCost
    from workers.robot_models import quadratic_cost
    from workers.sim.gpmpc import build_gpmpc_policy

    loop = Loop(make_spec(cost="quadratic"))
    loop.step()
    p1 = loop.step()
    spec = p1.trials[0].policy
    assert isinstance(spec, GPMPCPolicySpec) and spec.cost == "quadratic"
    # the first plan's expected costs are the quadratic cost's, at the plan's predicted Gaussians
    cost = quadratic_cost(card_for(loop.spec.robot), "swingup", spec.cost_width)
    pred = p1.predictions
    assert isinstance(pred, FirstPlan) and pred.covs is not None
    want = [float(cost.expected(torch.tensor(m, dtype=torch.float64), torch.tensor(s, dtype=torch.float64)))
            for m, s in zip(pred.means[1:], pred.covs[1:], strict=True)]
    np.testing.assert_allclose(pred.expected_costs, want, rtol=1e-9)
    assert max(want) > 1.0  # unsaturated: the hanging pole costs about 8 a step, the saturating cost below 1
    robot = make_robot(loop.spec.robot, loop.spec.task)
    policy = build_gpmpc_policy(spec, robot, np.random.default_rng(0), PolicyContext(model=loop.models[1]))
    assert isinstance(policy.controller.cost, QuadraticCost)
    r = loop.trials[1].result
    assert r is not None and r.failure_reason is None and r.steps == STEPS
