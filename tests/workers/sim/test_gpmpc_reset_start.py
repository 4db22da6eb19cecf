"""GP-MPC on a task that starts from a Gymnasium environment's reset: the learner plans from a start fitted to the
trials' first states, the worker's controller (real-time iteration on) plans step 0 when it comes, under the card's
constraint, on the real ``Pendulum-v1``."""

from __future__ import annotations

import base64

from robots.cards import spec_from_data
from schemas.gpmpc import GPMPCPolicySpec, StateConstraint
from schemas.messages import LearnJob, RolloutJob, TrialRecord
from tests.helpers.pilco_loop import FakeData
from workers.learner.strategies import get_strategy
from workers.recording import write_trial_mcap
from workers.sim.policies import PolicyContext
from workers.sim.rollout import run_rollout


def test_gpmpc_runs_a_reset_start_task_end_to_end() -> None:
    s = spec_from_data({
        "name": "g", "robot": {"name": "gym", "tasks": [{
            "name": "swingup", "start": "reset", "target": {"cos_theta": 1.0, "sin_theta": 0.0},
            "weights": {"cos_theta": 1.0, "sin_theta": 1.0},
            "constraints": [{"coeffs": {"theta_dot": 1.0}, "upper": 6.0}]}]},
        "task": {"name": "swingup", "duration_s": 1.0},
        "algorithm": {"kind": "gpmpc", "horizon": 5, "gp_iters": 10, "gp_restarts": 1, "max_iters": 5,
                      "guide_iters": 0, "rti": True},
        "budget": {"max_trials": 2}, "seed": 1})
    data, trials = FakeData(), list[TrialRecord]()
    for it in range(2):
        job = LearnJob(experiment_id="gpmpc-reset", iteration=it, spec=s, trials=trials, remaining_trials=2 - it)
        p = get_strategy("gpmpc").propose(job, data.accessor)
        (ts,) = p.trials[:1]
        rj = RolloutJob(experiment_id="gpmpc-reset", trial_index=it, robot=s.robot, task=s.task, trial=ts)
        traj = run_rollout(rj, context=PolicyContext(model=base64.b64decode(p.model_b64)) if p.model_b64 else None)
        assert traj.result is not None and traj.result.failure_reason is None and traj.result.steps == 20
        data.files[it] = write_trial_mcap(rj, traj)
        trials.append(TrialRecord(index=it, state="done", spec=ts, result=traj.result))
    assert isinstance(ts.policy, GPMPCPolicySpec)
    assert ts.policy.constraints == [StateConstraint(coeffs=[0.0, 0.0, 1.0], upper=6.0)]
    assert traj.step_info is not None and len(traj.step_info) == 20 and "plan_ms" in traj.step_info[0]
