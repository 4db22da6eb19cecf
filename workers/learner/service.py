"""The learner service: leases learn jobs and turns trial data into the next trials (step 5).

``gplab learner --connect tcp/HOST:7447`` runs :func:`main`. For each learn job it picks the
strategy named by the spec's ``algorithm.kind``, gives it the trial records and a
:class:`~workers.learner.strategies.TrialData` accessor that fetches recorded MCAP files and stored model
artifacts (a named model the experiment starts from, ``job.base_model``) from the orchestrator on
demand, and completes the lease with the strategy's proposal; a trial the strategy quarantined (a record or file that
breaks the contract, :mod:`workers.learner.strategies.screening`) is logged as a warning. A strategy that
raises becomes a failed, retryable completion carrying the reason. Each proposal's predictions and
diagnostics also go to the experiment's Rerun recording (:mod:`orchestrator.telemetry.learner`; saved
under ``--data-dir``, live to ``--rerun-url``), best effort; what is drawn is read from the proposal
alone (for BO, the ``slices`` of its :class:`~schemas.predictions.BOPredictions`, the posterior slices
through the incumbent). Damage recovery's pictures (the behaviour map of ``map_elites``, the prior,
posterior and trials of ``ite``) are drawn by :mod:`workers.learner.damage_view` from the proposal's
archive and the named map.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from collections.abc import Callable, Sequence

from orchestrator.client.pages import all_trials
from orchestrator.telemetry.learner import DiagnosticsTable, log_proposal
from orchestrator.telemetry.monitor import Monitor, safe_name
from schemas.endpoints import TRIAL_DATA, TRIALS
from schemas.errors import GplabError
from schemas.messages import (
    Completion,
    LearnJob,
    Lease,
    TrialDataRequest,
    TrialRecord,
    TrialsReply,
    TrialsRequest,
)
from workers.cache import ArtifactCache
from workers.learner.damage_view import DamageViews
from workers.learner.strategies import TrialData, get_strategy
from workers.runtime import Handler, JobContext, OrchestratorLink, model_fetcher
from workers.shell import Service, run_service, service_parser

log = logging.getLogger("gplab.learner")


def trial_fetcher(client: OrchestratorLink, experiment_id: str) -> Callable[[int], bytes]:
    """``fetch(index) -> bytes``: one trial's MCAP file of ``experiment_id`` from the orchestrator."""
    def fetch(index: int) -> bytes:
        data: bytes = client.call(TRIAL_DATA, TrialDataRequest(experiment_id=experiment_id, index=index),
                                  timeout=30.0)
        return data

    return fetch


class TrialHistory:
    """The trial records each experiment's learn jobs showed this learner (a few experiments, LRU).

    A learn job carries only the trials from ``first_trial`` on (the earlier ones are final); this fills
    in the rest from what an earlier job of the experiment brought, or fetches every record
    (``orch/trials``) when this learner has not seen them (a restart, another learner).

    Args:
        fetch_all: ``fetch_all(experiment_id) -> records`` of every trial.
        size: Experiments kept.
    """

    def __init__(self, fetch_all: Callable[[str], list[TrialRecord]], size: int = 32) -> None:
        self._fetch_all = fetch_all
        self._known: ArtifactCache[str, dict[int, TrialRecord]] = ArtifactCache(size)

    @property
    def fetches(self) -> int:
        """How many times every record of an experiment was fetched."""
        return self._known.fetches

    def complete(self, job: LearnJob) -> LearnJob:
        """``job`` with every trial (``first_trial = 0``)."""
        exp_id = job.experiment_id
        known = self._known.pop(exp_id) or {}
        if any(i not in known for i in range(job.first_trial)):
            known = self._known.get(exp_id, lambda: {t.index: t for t in self._fetch_all(exp_id)})
        known.update({t.index: t for t in job.trials})
        self._known.put(exp_id, known)
        return job.model_copy(update={"trials": [known[i] for i in sorted(known)], "first_trial": 0})


def trials_fetcher(client: OrchestratorLink) -> Callable[[str], list[TrialRecord]]:
    """``fetch(experiment_id) -> records``: every trial record of an experiment from the orchestrator, paged."""
    def call(req: TrialsRequest) -> TrialsReply:
        reply: TrialsReply = client.call(TRIALS, req, timeout=30.0)
        return reply

    def fetch(experiment_id: str) -> list[TrialRecord]:
        return all_trials(call, experiment_id)

    return fetch


def learn_handler(worker_id: str, client_of: Callable[[], OrchestratorLink], monitor: Monitor | None = None,
                  history: TrialHistory | None = None) -> Handler:
    history = history or TrialHistory(lambda exp_id: trials_fetcher(client_of())(exp_id))
    table = DiagnosticsTable()
    damage = DamageViews()

    def handle(lease: Lease, ctx: JobContext) -> Completion:
        job = lease.job
        if not isinstance(job, LearnJob):
            return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed", retryable=False,
                              failure_reason=f"a learner cannot run a {job.kind} job")
        t0 = time.perf_counter()
        strategy = get_strategy(job.spec.algorithm.kind)
        job = history.complete(job)
        data = TrialData(fetch=trial_fetcher(client_of(), job.experiment_id), fetch_model=model_fetcher(client_of()))
        try:
            proposal = strategy.propose(job, data)
        except GplabError as e:
            if e.retryable:  # the orchestrator was away while trial data was fetched: try the job again
                raise
            return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed", retryable=False,
                              failure_reason=str(e))
        proposal.diagnostics.setdefault("learn_wall_s", time.perf_counter() - t0)
        if proposal.diagnostics.get("quarantined_trials"):
            log.warning("%s iteration %d: %d trial(s) quarantined, learned without them: %s", job.experiment_id,
                        job.iteration, int(proposal.diagnostics["quarantined_trials"]), proposal.message)
        if monitor is not None:
            log_proposal(monitor, job, proposal, table)
            damage.log(monitor, job, proposal, data)
        log.info("%s iteration %d: %d trial(s) proposed in %.2f s%s", job.experiment_id, job.iteration,
                 len(proposal.trials), time.perf_counter() - t0, f" ({proposal.message})" if proposal.message else "")
        return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="done", proposal=proposal)

    return handle


def build_parser() -> argparse.ArgumentParser:
    ap = service_parser("gplab learner", "run a learner service", "learner")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("GPLAB_TORCH_THREADS", "1")),
                    help="torch threads for this learner (default 1)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def prepare() -> None:
        import torch

        # one learner = one core: BoTorch/gpytorch with several threads on a shared machine is often far
        # slower (and less reproducible) than with one; run more learners to use more cores
        torch.set_num_threads(args.threads)

    def handler_of(worker_id: str, client: OrchestratorLink, monitor: Monitor) -> Handler:
        return learn_handler(worker_id, lambda: client, monitor)

    def part_of(worker_id: str) -> str:
        return safe_name(worker_id if worker_id.startswith("learner") else f"learner-{worker_id}")

    return run_service(Service("gplab learner", "learner", "learner", handler_of, id_prefix="learner",
                               part_of=part_of, prepare=prepare), args)
