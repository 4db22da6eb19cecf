"""Paging through ``orch/trials``: every trial and proposal of an experiment, one bounded page at a time.

Where it sits: the orchestrator answers ``orch/trials`` with one page (at most
:data:`~schemas.messages.MAX_TRIALS_PAGE` trials and :data:`~schemas.messages.MAX_PROPOSALS_PAGE` proposals, the
cursors trial index and learn iteration), so an experiment of 10^5 trials is never read or sent whole per
request. Who needs all of them (the SDK's ``Experiment.trials()`` and ``proposals()``, the learner's trial
history, ``gplab report``) pages through here; ``gplab trials`` prints each page as it arrives.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

from schemas.messages import PROPOSALS_PAGE, TRIALS_PAGE, Proposal, TrialRecord, TrialsReply, TrialsRequest

#: ``call(request) -> reply`` of the trials endpoint.
TrialsCall = Callable[[TrialsRequest], TrialsReply]


def pages(call: TrialsCall, experiment_id: str, *, since: int = 0, limit: int = TRIALS_PAGE, trials: bool = True,
          proposals: bool = True, proposals_limit: int = PROPOSALS_PAGE) -> Iterator[TrialsReply]:
    """The replies of ``orch/trials`` from trial ``since`` on, until neither trials nor proposals remain.

    Args:
        call: Sends one :class:`~schemas.messages.TrialsRequest`.
        experiment_id: The experiment.
        since: The first trial index.
        limit: Trials per page (at least 1).
        trials: Whether to page through the trials.
        proposals: Whether to page through the proposals too (from iteration 0).
        proposals_limit: Proposals per page (at least 1).

    Raises:
        ValueError: a page limit below 1, or a reply whose cursor does not move on (a page that would repeat).
    """
    if limit < 1 or proposals_limit < 1:
        raise ValueError(f"expected page limits >= 1, got limit {limit} and proposals_limit {proposals_limit}")
    trials_at: int | None = since if trials else None
    props_at: int | None = 0 if proposals else None
    while trials_at is not None or props_at is not None:
        req = TrialsRequest(experiment_id=experiment_id, since=trials_at if trials_at is not None else 0,
                            limit=limit if trials_at is not None else 0,
                            proposals_since=props_at if props_at is not None else 0,
                            proposals_limit=proposals_limit if props_at is not None else 0)
        reply = call(req)
        yield reply
        trials_at = _advance(trials_at, reply.next_since, "trials")
        props_at = _advance(props_at, reply.next_proposals_since, "proposals")


def _advance(at: int | None, following: int | None, what: str) -> int | None:
    if at is None or following is None:
        return None
    if following <= at:
        raise ValueError(f"orch/trials: the {what} cursor did not move on ({at} -> {following}); stopped paging")
    return following


def all_trials(call: TrialsCall, experiment_id: str, since: int = 0) -> list[TrialRecord]:
    """Every trial of the experiment with index ``>= since``, in index order (paged)."""
    return [t for reply in pages(call, experiment_id, since=since, proposals=False) for t in reply.trials]


def all_proposals(call: TrialsCall, experiment_id: str) -> list[Proposal]:
    """Every proposal of the experiment, in iteration order (paged; no trial is fetched)."""
    out: list[Proposal] = []
    for reply in pages(call, experiment_id, trials=False):
        out += reply.proposals
    return out
