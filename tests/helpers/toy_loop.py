"""A fake trial loop fed by a toy objective, for the strategy tests: specs, learn jobs, trial records.

The loop plays the orchestrator's part in memory: it asks a strategy for a proposal, "runs" each
proposed trial by evaluating a cost function on the policy gains, stores a TrialRecord and queues the
next learn job when the batch is complete. No worker, bus or database is involved. :class:`Toy` is the
namespace the ``toy`` fixture hands to the tests.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from schemas.messages import LearnJob, Proposal, TrialRecord, TrialResult
from schemas.specs import ExperimentSpec, TrialSpec
from workers.learner.strategies import get_strategy, policy_to_params

#: Minimum of the toy bowl, inside the default box [-2, 2]^4 and away from its centre.
X_STAR = (0.5, -0.8, 1.1, -0.3)
BOX = [(-2.0, 2.0)] * 4


def bowl(params: Sequence[float]) -> float:
    """Quadratic bowl with minimum 0 at :data:`X_STAR`."""
    return float(sum((p - c) ** 2 for p, c in zip(params, X_STAR, strict=True)))


def make_spec(kind: str, seed: int = 0, bounds: Sequence[tuple[float, float]] = BOX, **alg: Any) -> ExperimentSpec:
    """A cart-pole balance spec whose algorithm is ``kind`` with extra config fields ``alg``."""
    return ExperimentSpec.model_validate(
        {
            "name": "strategy-test",
            "robot": {"name": "cartpole"},
            "task": {"name": "balance"},
            "algorithm": {"kind": kind, "bounds": [list(b) for b in bounds], **alg},
            "budget": {"max_trials": 1000},
            "seed": seed,
        }
    )


def record(index: int, trial: TrialSpec, cost: float | None, state: str = "done", **result: Any) -> TrialRecord:
    """A stored trial; ``cost=None`` leaves the result out."""
    res = None
    if cost is not None:
        res = TrialResult(total_cost=cost, success=False, steps=30, interaction_s=3.0, **result)
    return TrialRecord(index=index, state=state, spec=trial, result=res)


def make_job(spec: ExperimentSpec, trials: list[TrialRecord], iteration: int | None = None,
             parallelism: int = 4, remaining: int = 100) -> LearnJob:
    """A learn job; the iteration defaults to 0 for no trials and 1 otherwise."""
    it = iteration if iteration is not None else (1 if trials else 0)
    return LearnJob(experiment_id="exp", iteration=it, spec=spec, trials=trials, parallelism=parallelism,
                    remaining_trials=remaining)


def run_loop(spec: ExperimentSpec, budget: int, cost: Callable[[Sequence[float]], float] = bowl,
             parallelism: int = 2) -> tuple[list[TrialRecord], list[Proposal]]:
    """Run a whole experiment of ``budget`` trials in memory; return the trials and proposals."""
    strategy = get_strategy(spec.algorithm.kind)
    trials: list[TrialRecord] = []
    proposals: list[Proposal] = []
    iteration = 0
    while len(trials) < budget:
        job = make_job(spec, list(trials), iteration, parallelism, budget - len(trials))
        proposal = strategy.propose(job)
        assert proposal.trials, "a strategy with budget left must propose trials"
        proposals.append(proposal)
        for ts in proposal.trials[: budget - len(trials)]:
            params = policy_to_params(ts.policy)
            assert params is not None
            trials.append(record(len(trials), ts, cost(params)))
        iteration += 1
    return trials, proposals


def best_cost(trials: Sequence[TrialRecord]) -> float:
    return min(t.result.total_cost for t in trials if t.result is not None)


def params_of(proposal: Proposal) -> list[list[float]]:
    rows = [policy_to_params(t.policy) for t in proposal.trials]
    assert all(r is not None for r in rows)
    return rows  # type: ignore[return-value]


class Toy:
    """Namespace handed to tests by the ``toy`` fixture."""

    X_STAR = X_STAR
    BOX = BOX
    bowl = staticmethod(bowl)
    make_spec = staticmethod(make_spec)
    record = staticmethod(record)
    make_job = staticmethod(make_job)
    run_loop = staticmethod(run_loop)
    best_cost = staticmethod(best_cost)
    params_of = staticmethod(params_of)
