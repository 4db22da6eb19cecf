"""Dispatch benchmark: orchestrator throughput (trials/s) and lease-to-completion latency.

Starts a real orchestrator process on loopback, one trivial learner that proposes the budget in
batches of 1000 (the most one proposal may carry), and N trivial worker processes that lease a
rollout job and complete it at once with a real trial MCAP file of ``--mcap-bytes`` (default 20 kB;
0: no file, the figure of earlier sessions). Each worker times every trial from the moment its lease
reply arrives to the moment the orchestrator acknowledges the completion, which includes writing the
file and the durable SQLite commit (the files of a burst are synced together, just before it).

    python benchmarks/dispatch.py [--workers 1,2,3,4] [--trials 5000] [--sync full] [--mcap-bytes 20000]

Each worker count is a fresh orchestrator. Workers run a closed loop, so by Little's law the mean
latency is about ``workers / throughput``: more workers raise throughput until the orchestrator's
engine thread saturates, then only add queueing delay. Prints JSON and writes
``benchmarks/results/dispatch.json``. Targets: >= 1000 trials/s and p99 <= 5 ms.

With ``--sync full`` every acknowledged trial has waited for one fsync of SQLite's write-ahead log, so
the disk's fsync latency bounds the trial latency from below; the script measures it on the data
dir's file system (``fsync_ms``, 4 KiB appends) and records it beside the load average, so that a run
on a slow or busy disk reads as such.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harness import connect, free_port  # noqa: E402

from orchestrator.client.bus import call, open_client  # noqa: E402
from robots.cards import spec_from_data  # noqa: E402
from schemas import keys  # noqa: E402
from schemas.endpoints import COMPLETE, LEASE  # noqa: E402
from schemas.messages import (  # noqa: E402
    Completion,
    CompletionReply,
    LearnJob,
    LeaseReply,
    LeaseRequest,
    Proposal,
    TrialResult,
    WorkerDescriptor,
)
from schemas.specs import RandomPolicySpec, TrialSpec  # noqa: E402

LAB = keys.DEFAULT_LAB


def fsync_latency(directory: Path, n: int = 300) -> dict[str, float]:
    """Percentiles (ms) of ``fsync`` after a 4 KiB append, in ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "fsync-probe"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    times = []
    try:
        for _ in range(n):
            os.write(fd, b"\0" * 4096)
            t0 = time.perf_counter()
            os.fsync(fd)
            times.append((time.perf_counter() - t0) * 1e3)
    finally:
        os.close(fd)
        path.unlink()
    times.sort()
    return {"p50": round(times[n // 2], 3), "p99": round(times[int(n * 0.99)], 3), "max": round(times[-1], 3)}


def trial_file(size: int) -> tuple[str | None, TrialResult]:
    """A real trial MCAP file (``workers.recording``) of about ``size`` bytes, base64 (``None`` for 0), and the
    result its records agree with."""
    if size <= 0:
        return None, TrialResult(total_cost=1.0, success=False, steps=1, interaction_s=0.1)
    import numpy as np

    from schemas.messages import RolloutJob
    from schemas.robots import CartPoleConfig
    from schemas.specs import TaskConfig
    from workers.recording import Trajectory, write_trial_mcap

    rng = np.random.default_rng(0)
    steps = 8
    while True:
        costs = rng.random(steps)  # the result agrees with the records: the orchestrator checks the file
        traj = Trajectory(states=rng.standard_normal((steps + 1, 4)), actions=rng.standard_normal((steps, 1)),
                          costs=costs, times=np.arange(steps + 1) * 0.1,
                          result=TrialResult(total_cost=float(np.sum(costs)), success=False, steps=steps,
                                             interaction_s=0.1 * steps),
                          dt=0.1)
        job = RolloutJob(experiment_id="dispatch", trial_index=0, robot=CartPoleConfig(),
                         task=TaskConfig(name="balance", duration_s=0.1 * steps),
                         trial=TrialSpec(policy=RandomPolicySpec(), seed=0))
        data = write_trial_mcap(job, traj)
        if len(data) >= size:
            assert traj.result is not None
            return base64.b64encode(data).decode(), traj.result
        steps = max(steps + 1, int(steps * size / len(data)))


def trivial_worker(endpoint: str, worker_id: str, role: str, out: Path, idle_exit_s: float,
                   mcap_bytes: int) -> None:
    """Lease, complete at once (with the trial file), record (lease received, completion acknowledged) times."""
    mcap, result = trial_file(mcap_bytes if role == "sim" else 0)
    s = open_client(endpoint)
    token = s.liveliness().declare_token(keys.alive(LAB, worker_id))
    desc = WorkerDescriptor(worker_id=worker_id, role=role, robot="cartpole" if role == "sim" else None)
    times: list[tuple[float, float]] = []
    last_work = time.monotonic()
    nxt = None
    while time.monotonic() - last_work < idle_exit_s:
        lease, nxt = nxt, None
        if lease is None:
            reply = call(s, LAB, LEASE, LeaseRequest(worker=desc, wait_s=1.0), timeout=5)
            assert isinstance(reply, LeaseReply)
            lease = reply.lease
        if lease is None:
            continue
        t0 = time.perf_counter()
        if isinstance(lease.job, LearnJob):
            n = min(lease.job.remaining_trials, 1000)
            trials = [TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(n)]
            c = Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="done",
                           proposal=Proposal(iteration=lease.job.iteration, trials=trials))
        else:
            c = Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="done", result=result,
                           mcap_b64=mcap, next_lease=LeaseRequest(worker=desc, wait_s=0))
        ack = call(s, LAB, COMPLETE, c, timeout=10)
        assert isinstance(ack, CompletionReply) and ack.accepted
        nxt = ack.lease
        if role == "sim":
            times.append((t0, time.perf_counter()))
        last_work = time.monotonic()
    token.undeclare()
    s.close()
    out.write_text(json.dumps(times))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", default="1,2,3,4", help="comma-separated worker counts to measure")
    ap.add_argument("--trials", type=int, default=5000)
    ap.add_argument("--sync", default="full", choices=["full", "normal"], help="orchestrator --sync setting")
    ap.add_argument("--no-rerun", action="store_true", help="run the orchestrator without Rerun telemetry")
    ap.add_argument("--mcap-bytes", type=int, default=20_000,
                    help="size of the trial file each completion carries (0: none)")
    ap.add_argument("--role", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--id", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "dispatch.json")
    args = ap.parse_args()
    if args.role:
        trivial_worker(args.endpoint, args.id, args.role, Path(args.out), idle_exit_s=3.0,
                       mcap_bytes=args.mcap_bytes)
        return 0
    runs = [run_once(int(n), args.trials, args.sync, not args.no_rerun, args.mcap_bytes)
            for n in args.workers.split(",")]
    res = {
        "benchmark": "dispatch",
        "targets": {"throughput_trials_per_s": 1000, "p99_ms": 5.0},
        "runs": runs,
        "meets_targets_at_workers": [r["workers"] for r in runs if r["meets_targets"]],
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "measured": "worker-side, lease reply received -> completion acknowledged (after the durable commit); "
                    "each completion carries the next lease request",
    }
    print(json.dumps(res, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")
    return 0


def run_once(workers: int, trials: int, sync: str, rerun: bool, mcap_bytes: int) -> dict[str, object]:
    tmp = Path(tempfile.mkdtemp(prefix="gplab-dispatch-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, GPLAB_LOG="WARNING")
    procs = [subprocess.Popen([sys.executable, "-m", "orchestrator", "orchestrator", "--listen", endpoint,
                               "--data-dir", str(tmp / "data"), "--sync", sync, *([] if rerun else ["--no-rerun"])],
                              cwd=ROOT, env=env)]
    fsync_ms = fsync_latency(tmp / "probe")
    load_before = os.getloadavg()[0]
    try:
        with connect(endpoint, timeout=30.0) as lab:
            roles = [("learner", "bench-learner")] + [("sim", f"bench-w{k}") for k in range(workers)]
            for role, wid in roles:
                procs.append(subprocess.Popen(
                    [sys.executable, __file__, "--role", role, "--endpoint", endpoint, "--id", wid,
                     "--out", str(tmp / f"{wid}.json"), "--mcap-bytes", str(mcap_bytes)], cwd=ROOT, env=env))
            time.sleep(1.0)  # let every worker connect before work appears
            spec = spec_from_data({
                "name": "dispatch", "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": 0.1},
                "algorithm": {"kind": "random", "bounds": [[0, 1]] * 4, "batch_size": 1},
                "budget": {"max_trials": trials}})
            exp = lab.submit(spec)
            final = exp.wait(timeout=600, poll_s=1.0)
        for p in procs[1:]:
            p.wait(60)
        spans = []
        for k in range(workers):
            spans += [tuple(x) for x in json.loads((tmp / f"bench-w{k}.json").read_text())]
        lat = sorted((b - a) * 1e3 for a, b in spans)
        wall = max(b for _, b in spans) - min(a for a, _ in spans)
        p99 = lat[int(len(lat) * 0.99)]
        res = {
            "workers": workers,
            "trials": len(spans),
            "experiment_state": final.state,
            "sqlite_synchronous": sync.upper(),
            "orchestrator_rerun_telemetry": rerun,
            "mcap_bytes_per_trial": mcap_bytes,
            "throughput_trials_per_s": round(len(spans) / wall, 1),
            "latency_ms": {"p50": round(lat[len(lat) // 2], 3), "p99": round(lat[int(len(lat) * 0.99)], 3),
                           "max": round(lat[-1], 3)},
            "meets_targets": len(spans) / wall >= 1000 and p99 <= 5.0,
            "fsync_ms": fsync_ms,
            "load_avg_1min": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
        }
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)
    print(json.dumps(res), file=sys.stderr)
    return res


if __name__ == "__main__":
    sys.exit(main())
