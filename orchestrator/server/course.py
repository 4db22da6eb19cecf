"""The course of an experiment: what a done trial, a proposal or a failed attempt leads to, and its end.

Where it sits: the engine (:mod:`orchestrator.server.engine`) checks a request, writes its files, and then
calls one of these functions over its :class:`~orchestrator.server.ledger.Ledger`, in the request's
SAVEPOINT: :func:`rollout_done` (step 4 of the loop), :func:`check_proposal` and :func:`proposal_done`
(step 5), :func:`fail_attempt` (a worker's failure, a lost worker, an expired lease). Each ends by asking
the pure :mod:`orchestrator.server.scheduler` what comes next (:func:`plan`): a learn job, the end of the
experiment (:func:`finish`), or nothing yet. Nothing here touches the bus or a file.
"""

from __future__ import annotations

from pathlib import Path

from orchestrator.server import scheduler
from orchestrator.server.index import LEARNER
from orchestrator.server.ledger import Ledger
from orchestrator.server.rows import JobRow
from schemas.errors import SpecError
from schemas.messages import Proposal, TrialResult, TrialState


def plan(ledger: Ledger, exp_id: str) -> None:
    """Queue the experiment's next learn job, or finish it, as the scheduler decides."""
    s = ledger.index.stats[exp_id]
    d = scheduler.plan(s.view(ledger.spec(exp_id).budget))
    if d.action == "learn":
        ledger.queue_job(exp_id, "learn", LEARNER, None, s.iteration, ledger.clock())
    elif d.action == "finish":
        finish(ledger, exp_id, "done", d.reason)


def finish(ledger: Ledger, exp_id: str, state: str, reason: str) -> None:
    """End an experiment (``done``, ``failed``, ``cancelled``): its open jobs and their trials are cancelled."""
    now = ledger.clock()
    for job in ledger.store.jobs_of(exp_id, ("queued", "leased")):
        ledger.close_job(job, "cancelled", now, reason)
        if job.trial_idx is not None:
            old: TrialState = "running" if job.state == "leased" else "queued"
            ledger.move_trial(exp_id, job.trial_idx, old, "cancelled", reason=reason)
    ledger.event(exp_id, "finished", state=state, message=reason)  # while the index still knows the experiment
    ledger.close_experiment(exp_id, state, reason, now)


def fail_attempt(ledger: Ledger, job: JobRow, reason: str, retryable: bool) -> None:
    """Record a failed attempt of a leased job: requeued while attempts remain, else the trial fails (a
    learn job's failure ends its experiment)."""
    now = ledger.clock()
    spec = ledger.spec(job.experiment_id)
    ledger.store.record_failure(job.id, job.attempt, job.worker_id, reason, now)
    if scheduler.after_failure(job.attempt, spec.max_attempts, retryable) == "requeue":
        ledger.requeue_job(job, now)
        if job.trial_idx is not None:
            ledger.move_trial(job.experiment_id, job.trial_idx, "running", "queued", reason=reason)
        ledger.event(job.experiment_id, "requeued", trial_index=job.trial_idx,
                     message=f"attempt {job.attempt} failed: {reason}; requeued")
        return
    ledger.close_job(job, "failed", now, reason)
    if job.kind == "learn":
        finish(ledger, job.experiment_id, "failed", f"learner failed after {job.attempt} attempt(s): {reason}")
        return
    assert job.trial_idx is not None
    ledger.move_trial(job.experiment_id, job.trial_idx, "running", "failed", reason=reason)
    ledger.event(job.experiment_id, "trial_failed", trial_index=job.trial_idx, message=reason)
    plan(ledger, job.experiment_id)


def rollout_done(ledger: Ledger, job: JobRow, result: TrialResult, worker_id: str, path: Path | None,
                 size: int | None, digest: str | None) -> None:
    """A rollout's result, its trial file already in place (``path``, ``None``: the worker sent none)."""
    assert job.trial_idx is not None
    ledger.trial_done(job.experiment_id, job.trial_idx, result, path, worker_id, size, digest)
    ledger.close_job(job, "done", ledger.clock())
    stats = ledger.index.stats[job.experiment_id]
    ledger.event(job.experiment_id, "trial_done", trial_index=job.trial_idx, total_cost=result.total_cost,
                 success=result.success, best_cost=stats.best[0] if stats.best else None,
                 message=f"trial {job.trial_idx}: cost {result.total_cost:.3f}" + (" (success)" if result.success
                                                                                   else ""))
    plan(ledger, job.experiment_id)


def check_proposal(ledger: Ledger, job: JobRow, p: Proposal | None, max_proposal_trials: int) -> Proposal:
    """The proposal of a learn completion, checked against its job, the budget left and the lab's bound.

    Raises:
        SpecError: no proposal, another iteration's, more trials than were asked for, or a trial of a robot
            variant the experiment does not have.
    """
    if p is None:
        raise SpecError("proposal: a learn completion with outcome 'done' must carry a Proposal")
    exp_id = job.experiment_id
    iteration = int(job.iteration or 0)
    if p.iteration != iteration:
        raise SpecError(f"proposal.iteration is {p.iteration}; this learn job is iteration {iteration}")
    spec = ledger.spec(exp_id)
    created = ledger.index.stats[exp_id].created
    asked = min(max_proposal_trials, max(0, spec.budget.max_trials - created))
    if len(p.trials) > asked:
        raise SpecError(f"proposal.trials: {len(p.trials)} trials; this learn job asked for at most {asked} "
                        "(what is left of the budget, and the lab's bound)")
    for k, t in enumerate(p.trials):
        try:
            spec.check_variant(t.variant)
        except ValueError as e:
            raise SpecError(f"proposal.trials[{k}].variant: {e}") from None
    return p


def proposal_done(ledger: Ledger, job: JobRow, p: Proposal, now: float) -> None:
    """A checked proposal (its model artifact already stored, its bytes dropped), accepted at ``now``: its
    trials are created and queued within the budget, the experiment moves to the next iteration."""
    exp_id = job.experiment_id
    iteration = int(job.iteration or 0)
    spec = ledger.spec(exp_id)
    created = ledger.index.stats[exp_id].created
    n = scheduler.trials_to_create(len(p.trials), created, spec.budget.max_trials)
    for k, t in enumerate(p.trials[:n]):
        ledger.add_trial(exp_id, created + k, t.model_copy(update={"iteration": iteration}), iteration)
        ledger.queue_job(exp_id, "rollout", spec.robot.name, created + k, iteration, now)
    ledger.record_proposal(exp_id, p.model_copy(update={"stop": p.stop or not p.trials}), now)
    ledger.close_job(job, "done", now)
    ledger.event(exp_id, "proposal", message=p.message or f"iteration {iteration}: {n} trial(s) proposed",
                 trial_index=created if n else None, expected_cost_before=p.expected_cost_before,
                 expected_cost_after=p.expected_cost_after)
    plan(ledger, exp_id)
