"""The sim worker process: one simulated robot serving rollout jobs (steps 3-4 of the loop).

``gplab worker --robot cartpole --connect tcp/HOST:7447`` runs :func:`main`: it joins the lab as a
Zenoh client (waiting for the router, reconnecting after a restart), leases rollout jobs for its
robot, runs each in MuJoCo with :func:`workers.sim.rollout.run_rollout`, records the trial's MCAP
file in memory and completes the lease with the result plus the file's bytes. No shared filesystem
is needed between the worker's host and the orchestrator's.
"""

from __future__ import annotations

import argparse
import base64
import logging
import os
import socket
import sys
import time
from collections.abc import Sequence

from robots.base import Robot
from schemas import keys
from schemas.messages import Completion, Lease, RolloutJob, WorkerDescriptor
from workers.runtime import JobContext, LeaseLoop, new_worker_id, stop_on_signals
from workers.sim.recording import write_trial_mcap
from workers.sim.rollout import StepCallback, run_rollout

log = logging.getLogger("gplab.worker.sim")


def pacer(realtime: float) -> StepCallback | None:
    """An ``on_step`` hook that paces the simulation at ``realtime`` x wall-clock speed (0: as fast as it goes)."""
    if realtime <= 0:
        return None
    start: list[float] = []

    def on_step(robot: Robot, k: int, state: object, action: object, cost: float) -> None:
        if not start:
            start.append(time.monotonic())
        due = start[0] + (k + 1) * robot.dt / realtime
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    return on_step


def rollout_handler(worker_id: str, realtime: float = 0.0):  # type: ignore[no-untyped-def]
    def handle(lease: Lease, ctx: JobContext) -> Completion:
        job = lease.job
        if not isinstance(job, RolloutJob):
            return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed", retryable=False,
                              failure_reason=f"a sim worker cannot run a {job.kind} job")
        traj = run_rollout(job, should_stop=ctx.should_stop, on_step=pacer(realtime))
        if traj.cancelled:
            return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed",
                              failure_reason="cancelled", retryable=False)
        data = write_trial_mcap(job, traj) if job.record else None
        r = traj.result
        log.info("%s trial %d: cost %.3f%s in %d steps", job.experiment_id, job.trial_index, r.total_cost,
                 " (success)" if r.success else "", r.steps)
        return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="done", result=r,
                          mcap_b64=base64.b64encode(data).decode() if data is not None else None)

    return handle


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="gplab worker", description="run a simulated robot worker")
    ap.add_argument("--robot", required=True, help="robot this worker simulates (e.g. cartpole)")
    ap.add_argument("--connect", default=None, help="orchestrator endpoint (default $GPLAB_CONNECT or local)")
    ap.add_argument("--lab", default=os.environ.get("GPLAB_LAB", keys.DEFAULT_LAB))
    ap.add_argument("--id", default=None, help="worker id (default: robot-host-pid-xxxx)")
    ap.add_argument("--realtime", type=float, default=float(os.environ.get("GPLAB_REALTIME", "0")),
                    help="pace the simulation at this multiple of real time (default 0: as fast as possible)")
    ap.add_argument("--log-level", default=os.environ.get("GPLAB_LOG", "INFO"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from robots.registry import robot_names

    if args.robot not in robot_names():
        print(f"gplab worker: unknown robot {args.robot!r}; available: {', '.join(robot_names())}", file=sys.stderr)
        return 2
    worker_id = args.id or new_worker_id(args.robot)
    desc = WorkerDescriptor(worker_id=worker_id, role="sim", robot=args.robot, host=socket.gethostname(),
                            pid=os.getpid())
    loop = LeaseLoop(desc, rollout_handler(worker_id, args.realtime), connect=args.connect, lab=args.lab)
    stop_on_signals(loop)
    try:
        loop.run()
    finally:
        loop.close()
        log.info("worker %s stopped", worker_id)
    return 0
