"""The learner service: leases learn jobs and turns trial data into the next trials (step 5).

``gplab learner --connect tcp/HOST:7447`` runs :func:`main`. For each learn job it picks the
strategy named by the spec's ``algorithm.kind``, gives it the trial records and a
:class:`~workers.learner.strategies.TrialData` accessor that fetches recorded MCAP files from the
orchestrator on demand, and completes the lease with the strategy's proposal. A strategy that
raises becomes a failed, retryable completion carrying the reason.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import time
from collections.abc import Callable, Sequence

import zenoh

from orchestrator.bus import request
from schemas import keys
from schemas.errors import SpecError
from schemas.messages import Completion, LearnJob, Lease, TrialDataRequest, WorkerDescriptor
from workers.learner.strategies import TrialData, get_strategy
from workers.runtime import JobContext, LeaseLoop, new_worker_id, stop_on_signals

log = logging.getLogger("gplab.learner")


def trial_fetcher(session: zenoh.Session, lab: str, experiment_id: str) -> Callable[[int], bytes]:
    def fetch(index: int) -> bytes:
        data = request(session, keys.orch(lab, "trial-data"),
                       TrialDataRequest(experiment_id=experiment_id, index=index), None, timeout=30.0)
        assert isinstance(data, bytes)
        return data

    return fetch


def learn_handler(worker_id: str, lab: str, session_of: Callable[[], zenoh.Session]):  # type: ignore[no-untyped-def]
    def handle(lease: Lease, ctx: JobContext) -> Completion:
        job = lease.job
        if not isinstance(job, LearnJob):
            return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed", retryable=False,
                              failure_reason=f"a learner cannot run a {job.kind} job")
        t0 = time.perf_counter()
        strategy = get_strategy(job.spec.algorithm.kind)
        data = TrialData(fetch=trial_fetcher(session_of(), lab, job.experiment_id))
        try:
            proposal = strategy.propose(job, data)
        except SpecError as e:
            return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed", retryable=False,
                              failure_reason=str(e))
        proposal.diagnostics.setdefault("learn_wall_s", time.perf_counter() - t0)
        log.info("%s iteration %d: %d trial(s) proposed in %.2f s%s", job.experiment_id, job.iteration,
                 len(proposal.trials), time.perf_counter() - t0, f" ({proposal.message})" if proposal.message else "")
        return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="done", proposal=proposal)

    return handle


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="gplab learner", description="run a learner service")
    ap.add_argument("--connect", default=None, help="orchestrator endpoint (default $GPLAB_CONNECT or local)")
    ap.add_argument("--lab", default=os.environ.get("GPLAB_LAB", keys.DEFAULT_LAB))
    ap.add_argument("--id", default=None)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("GPLAB_TORCH_THREADS", "1")),
                    help="torch threads for this learner (default 1)")
    ap.add_argument("--log-level", default=os.environ.get("GPLAB_LOG", "INFO"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    import torch

    # one learner = one core: BoTorch/gpytorch with several threads on a shared machine is often far
    # slower (and less reproducible) than with one; run more learners to use more cores
    torch.set_num_threads(args.threads)
    worker_id = args.id or new_worker_id("learner")
    desc = WorkerDescriptor(worker_id=worker_id, role="learner", host=socket.gethostname(), pid=os.getpid())
    holder: list[LeaseLoop] = []
    loop = LeaseLoop(desc, learn_handler(worker_id, args.lab, lambda: holder[0].session), connect=args.connect,
                     lab=args.lab)
    holder.append(loop)
    stop_on_signals(loop)
    try:
        loop.run()
    finally:
        loop.close()
        log.info("learner %s stopped", worker_id)
    return 0
