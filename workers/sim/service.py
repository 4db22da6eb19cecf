"""The sim worker process: one simulated robot serving rollout jobs (steps 3-4 of the loop).

``gplab worker --robot cartpole --connect tcp/HOST:7447`` runs :func:`main` (``--robot gym:ENV_ID`` and
``--robot-card FILE`` name a lab's own robot, checked before anything connects: :mod:`workers.sim.options`,
which also says which robot name a worker serves): it joins the lab as a
Zenoh client (waiting for the router, reconnecting after a restart), leases rollout jobs for its
robot, runs each in MuJoCo with :func:`workers.sim.rollout.run_rollout`, records the trial's MCAP
file in memory and completes the lease with the result plus the file's bytes. No shared filesystem
is needed between the worker's host and the orchestrator's. While it runs, each trial streams its
geometry, states, actions and costs to the experiment's Rerun recording
(:class:`workers.monitoring.sim.TrialStream`): always to ``<data-dir>/experiments/<id>/rerun/``, and
live to ``--rerun-url`` when given; monitoring is best effort and never fails a trial.
"""

from __future__ import annotations

import argparse
import base64
import logging
import os
import sys
from collections.abc import Callable, Sequence

import numpy as np

import workers.sim.gait  # noqa: F401  (registers the "gait" policy kind)
from orchestrator.client.shell import ExitCode
from orchestrator.telemetry.monitor import Monitor, safe_name
from robots.base import Robot
from robots.cards import card_for
from schemas.errors import NotFoundError, SpecError
from schemas.gpmpc import GPMPCPolicySpec, ModelRef
from schemas.messages import Completion, Lease, RolloutJob
from workers.cache import ArtifactCache
from workers.monitoring.sim import TrialStream
from workers.recording import write_trial_mcap
from workers.runtime import Handler, JobContext, OrchestratorLink, model_fetcher
from workers.shell import Service, run_service, service_parser
from workers.sim.options import WorkerRobot, worker_robot
from workers.sim.policies import PolicyContext
from workers.sim.rollout import StepCallback, run_rollout

log = logging.getLogger("gplab.worker.sim")


def chain(*hooks: StepCallback | None) -> StepCallback | None:
    """One ``on_step`` hook calling each given hook in order (``None`` when none is given)."""
    live = [h for h in hooks if h is not None]
    if not live:
        return None
    if len(live) == 1:
        return live[0]

    def on_step(robot: Robot, k: int, state: np.ndarray, action: np.ndarray, cost: float) -> None:
        for h in live:
            h(robot, k, state, action, cost)

    return on_step


class ModelCache:
    """Model artifacts a worker fetched, by sha256 (a few models, least recently used dropped).

    Args:
        fetch: ``fetch(experiment_id, iteration) -> bytes`` (the ``orch/model-data`` endpoint).
        size: Artifacts kept.
    """

    def __init__(self, fetch: Callable[[str, int], bytes], size: int = 8) -> None:
        self._fetch = fetch
        self.cache: ArtifactCache[str, bytes] = ArtifactCache(size)

    def get(self, experiment_id: str, ref: ModelRef) -> bytes:
        """The bytes of ``ref`` (fetched once; checked against the reference when the policy is built)."""
        return self.cache.get(ref.sha256, lambda: self._fetch(experiment_id, ref.iteration))


def constraint_lines(spec: GPMPCPolicySpec, state_names: Sequence[str]) -> dict[str, float]:
    """The bounds of the spec's one-dimension constraints by state name (the wall: ``{"x": -0.7}``)."""
    out: dict[str, float] = {}
    for c in spec.constraints:
        nonzero = [i for i, v in enumerate(c.coeffs) if v != 0.0]
        if len(nonzero) == 1 and nonzero[0] < len(state_names):
            out[state_names[nonzero[0]]] = c.upper / c.coeffs[nonzero[0]]
    return out


def rollout_handler(worker_id: str, realtime: float = 0.0, monitor: Monitor | None = None,
                    models: ModelCache | None = None) -> Handler:
    """The handler of rollout jobs: run the trial, record its MCAP file, complete with the result.

    Args:
        worker_id: This worker's id (in its completions).
        realtime: Pace the simulation at this multiple of real time (0: as fast as it goes).
        monitor: The Rerun sinks (``None``: no monitoring).
        models: Where GP-MPC trials get their model artifact (``None``: such trials fail).
    """
    def failed(lease: Lease, reason: str, retryable: bool) -> Completion:
        return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed", retryable=retryable,
                          failure_reason=reason)

    def handle(lease: Lease, ctx: JobContext) -> Completion:
        job = lease.job
        if not isinstance(job, RolloutJob):
            return failed(lease, f"a sim worker cannot run a {job.kind} job", False)
        context = PolicyContext()
        if isinstance(job.trial.policy, GPMPCPolicySpec):
            if models is None:
                return failed(lease, "this worker cannot fetch model artifacts", False)
            try:  # unreachable orchestrator: retried; a model that is not there: the trial cannot run
                context = PolicyContext(model=models.get(job.experiment_id, job.trial.policy.model))
            except NotFoundError as e:
                return failed(lease, f"model artifact: {e}", False)
        stream = TrialStream(monitor, job.experiment_id, job.trial_index) if monitor is not None else None
        if stream is not None and isinstance(job.trial.policy, GPMPCPolicySpec):
            stream.set_limits(constraint_lines(job.trial.policy, card_for(job.robot).state_names))
        hooks = chain(stream.on_step if stream is not None else None)
        try:  # paced: each step takes dt / realtime of wall time, a GP-MPC policy prepares in the rest of it
            traj = run_rollout(job, should_stop=ctx.should_stop, on_step=hooks,
                               on_info=stream.on_info if stream is not None else None, context=context,
                               realtime=realtime)
        except SpecError as e:  # the trial's policy cannot be built (a bad model artifact, a wrong shape)
            return failed(lease, str(e), False)
        if stream is not None and len(traj.states):
            stream.finish(initial_state=traj.states[0])
        if traj.cancelled:
            return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="failed",
                              failure_reason="cancelled", retryable=False)
        data = write_trial_mcap(job, traj) if job.record else None
        r = traj.result
        assert r is not None  # a rollout always reports its result
        log.info("%s trial %d: cost %.3f%s in %d steps", job.experiment_id, job.trial_index, r.total_cost,
                 " (success)" if r.success else "", r.steps)
        return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="done", result=r,
                          mcap_b64=base64.b64encode(data).decode() if data is not None else None)

    return handle


def build_parser() -> argparse.ArgumentParser:
    ap = service_parser("gplab worker", "run a simulated robot worker", "worker")
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument("--robot", help="robot this worker simulates: a robot's name (cartpole, arm, biped, mjcf, "
                       "gym, an installed plug-in's), or gym:ENV_ID for a Gymnasium worker (the environment is made "
                       "once at start; one that cannot be is refused)")
    which.add_argument("--robot-card", metavar="FILE",
                       help="a YAML or JSON file holding a robot config (a spec's robot: section, e.g. {name: mjcf, "
                       "model: arm.xml, ...}); the robot is built once per task before joining, and the worker "
                       "serves the config's name (mjcf, gym, ...): each job carries its own model or env")
    ap.add_argument("--realtime", type=float, nargs="?", const=1.0,
                    default=float(os.environ.get("GPLAB_REALTIME", "0")),
                    help="pace the simulation at this multiple of real time (bare flag: 1, each control step "
                         "takes the robot's dt; default 0: as fast as possible); GP-MPC's real-time iteration "
                         "prepares the next step in the rest of each period")
    return ap


def refused(robot: WorkerRobot) -> int | None:
    """``None`` when the worker can serve ``robot``, else the refusal's exit code (and its reason on stderr)."""
    if robot.refusal is None:
        return None
    print(f"gplab worker: {robot.refusal}", file=sys.stderr)
    return ExitCode.REFUSED


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    robot = worker_robot(args.robot, args.robot_card)

    def handler_of(worker_id: str, client: OrchestratorLink, monitor: Monitor) -> Handler:
        return rollout_handler(worker_id, args.realtime, monitor, ModelCache(model_fetcher(client)))

    return run_service(Service("gplab worker", "worker", "sim", handler_of, id_prefix=robot.name or "worker",
                               part_of=lambda worker_id: f"worker-{safe_name(worker_id)}", robot=robot.name,
                               prepare=lambda: refused(robot)), args)
