"""Rerun overhead benchmark: a sim worker's simulation speed with and without its Rerun trial stream.

Runs cart-pole rollouts the way the sim worker does (``run_rollout`` with the
:class:`workers.monitoring.sim.TrialStream` ``on_step`` hook and ``finish``) in four settings:

* ``off``: no monitoring (the un-instrumented speed);
* ``file``: the always-on ``.rrd`` file only;
* ``file+dead``: file plus a live stream to a closed port (an absent viewer);
* ``file+hub``: file plus a live stream to a real ``rerun --serve-grpc`` hub (skipped with ``--no-hub``).

Timing of an instrumented run ends when the file sink has written everything (``Monitor.flush``), so
work pushed onto the monitor's threads is counted. Settings are interleaved over ``--repeats``
rounds and the median is reported. Target: every instrumented setting keeps at least half of the
un-instrumented speed, with no dropped operations.

    python benchmarks/rerun_overhead.py [--trials 200] [--repeats 3] [--duration 3.0]

Prints JSON and writes ``benchmarks/results/rerun_overhead.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harness import free_port  # noqa: E402

from orchestrator.telemetry.monitor import Monitor  # noqa: E402
from schemas.messages import RolloutJob  # noqa: E402
from schemas.robots import CartPoleConfig  # noqa: E402
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec  # noqa: E402
from workers.monitoring.sim import TrialStream  # noqa: E402
from workers.sim.rollout import run_rollout  # noqa: E402

TARGET_RATIO = 0.5


def job(index: int, duration: float) -> RolloutJob:
    return RolloutJob(experiment_id="bench-rerun", trial_index=index, robot=CartPoleConfig(),
                      task=TaskConfig(name="swingup", duration_s=duration),
                      trial=TrialSpec(policy=RandomPolicySpec(), seed=index))


def run(trials: int, duration: float, monitor: Monitor | None) -> tuple[float, int]:
    """Seconds for ``trials`` rollouts (until the file sink caught up) and the control steps done."""
    jobs = [job(i, duration) for i in range(trials)]
    steps = 0
    t0 = time.perf_counter()
    for j in jobs:
        stream = TrialStream(monitor, j.experiment_id, j.trial_index) if monitor is not None else None
        traj = run_rollout(j, on_step=stream.on_step if stream is not None else None)
        if stream is not None:
            stream.finish(initial_state=traj.states[0])
        steps += traj.steps
    if monitor is not None:
        monitor.flush(timeout=120)
    return time.perf_counter() - t0, steps


def start_hub(port: int) -> subprocess.Popen[bytes]:
    exe = Path(sys.executable).with_name("rerun")
    binary = str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")
    proc = subprocess.Popen([binary, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc
        except OSError:
            time.sleep(0.1)
    raise RuntimeError("the rerun hub did not open its port")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=3.0, help="seconds per trial (10 control steps per s)")
    ap.add_argument("--no-hub", action="store_true", help="skip the setting with a real rerun hub")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "rerun_overhead.json")
    args = ap.parse_args()

    hub = None if args.no_hub else start_hub(hub_port := free_port())
    dead_url = f"rerun+http://127.0.0.1:{free_port()}/proxy"  # nothing listens there
    settings: dict[str, str | None] = {"file": None, "file+dead": dead_url}
    if hub is not None:
        settings["file+hub"] = f"rerun+http://127.0.0.1:{hub_port}/proxy"
    times: dict[str, list[float]] = {name: [] for name in ("off", *settings)}
    dropped: dict[str, int] = dict.fromkeys(settings, 0)
    steps = 0
    run(10, args.duration, None)  # warm-up (imports, caches)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.repeats):
                dt, steps = run(args.trials, args.duration, None)
                times["off"].append(dt)
                for name, url in settings.items():
                    monitor = Monitor(f"bench-{r}", Path(tmp) / name, url)
                    dt, _ = run(args.trials, args.duration, monitor)
                    times[name].append(dt)
                    dropped[name] += monitor.dropped
                    monitor.close(timeout=30, live_timeout=2)
    finally:
        if hub is not None:
            os.killpg(hub.pid, signal.SIGTERM)
            hub.wait(10)

    rate = {name: steps / statistics.median(ts) for name, ts in times.items()}
    runs = {name: {"steps_per_s": round(rate[name], 1), "trials_per_s": round(args.trials / statistics.median(ts), 2),
                   "ratio_to_off": round(rate[name] / rate["off"], 3), "dropped_ops": dropped.get(name, 0),
                   "seconds": [round(t, 3) for t in ts]} for name, ts in times.items()}
    res = {
        "benchmark": "rerun_overhead",
        "target": {"ratio_to_off_at_least": TARGET_RATIO, "dropped_ops": 0},
        "setting": {"robot": "cartpole", "task": "swingup", "trial_s": args.duration, "trials": args.trials,
                    "steps_per_trial": steps // args.trials, "repeats": args.repeats, "pose_every": 1},
        "runs": runs,
        "meets_target": all(v["ratio_to_off"] >= TARGET_RATIO and v["dropped_ops"] == 0
                            for k, v in runs.items() if k != "off"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    print(json.dumps(res, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
