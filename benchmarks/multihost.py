"""Multi-host benchmark: throughput and requeue times across hosts played by network namespaces (root).

The five hosts of ``tests/integration/test_multihost.py`` (``benchmarks/netns.py``): ``lab`` (orchestrator
and a learner), ``room`` (``gplab router``), ``w1`` and ``w2`` (a cart-pole worker each, behind the
router), ``user`` (the CLI), every link mutual TLS with that host's own certificate. Two parts:

* ``throughput``: a random-search experiment of ``--trials`` short trials (0.1 s of simulated time,
  as fast as the workers go, proposed in batches of 100) from the user's host: trials per second
  from the first to the last completed trial, through two TLS hops (worker -> router -> orchestrator);
* ``throughput_lossy``: the same with 100 ms of delay and 2 % loss each way on both worker links (a
  user-space link emulator, ``benchmarks/netem.py``: this kernel has no netem qdisc);
* ``requeue``: ``--cuts`` times, ``w1``'s link is cut while it runs a 2 s trial at real time; the
  seconds until that trial is leased by ``w2`` (target: lease TTL + 1 s), then the link returns.

    python benchmarks/multihost.py [--trials 200] [--cuts 5]

Prints JSON and writes ``benchmarks/results/multihost.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.netns import TTL, FiveHosts, Hosts, can_make_namespaces  # noqa: E402


def throughput(tmp: Path, trials: int, delay_s: float = 0.0, loss: float = 0.0) -> dict[str, float]:
    with Hosts(tmp / "logs") as hosts:
        lab = FiveHosts(tmp, hosts, worker_delay_s=delay_s, worker_loss=loss)
        lab.start(realtime=0.0)
        exp = lab.submit(trials=trials, duration=0.1, batch=min(trials, 100))
        lab.wait_done(exp, timeout=600)
        lab.counted_once(exp, trials)
        times = sorted(t for (t,) in lab.query(
            "SELECT updated_at FROM jobs WHERE experiment_id=? AND kind='rollout' AND state='done'", exp))
    span = times[-1] - times[0]
    return {"trials": trials, "span_s": round(span, 2), "trials_per_s": round((len(times) - 1) / span, 1),
            "worker_link_delay_s_each_way": delay_s, "worker_link_loss_each_way": loss}


def requeue(tmp: Path, cuts: int) -> dict[str, object]:
    out: list[float] = []
    with Hosts(tmp / "logs") as hosts:
        lab = FiveHosts(tmp, hosts)
        lab.start(realtime=1.0)
        exp = lab.submit(trials=4 * cuts + 4, duration=2.0)
        for _ in range(cuts):
            trial, _, cut = lab.cut_w1_mid_trial(exp, timeout=120)
            while not lab.query("SELECT 1 FROM jobs WHERE experiment_id=? AND trial_idx=? AND worker_id='w2' AND "
                                "state IN ('leased', 'done')", exp, trial):
                if time.monotonic() - cut > 60:
                    raise RuntimeError(f"trial {trial} never reached w2\n" + hosts.logs())
                time.sleep(0.02)
            out.append(time.monotonic() - cut)
            time.sleep(1.0)
            hosts.set_link(lab.w1_link, up=True)
            time.sleep(3.0)  # w1 rejoins (its session reconnects by itself)
        lab.wait_done(exp, timeout=600)
        lab.counted_once(exp, 4 * cuts + 4)
    out.sort()
    return {"cuts": cuts, "lease_ttl_s": TTL, "seconds": [round(x, 3) for x in out],
            "median_s": round(statistics.median(out), 3), "max_s": round(out[-1], 3), "target_s": TTL + 1.0,
            "met": out[-1] <= TTL + 1.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--cuts", type=int, default=5)
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "multihost.json")
    args = ap.parse_args()
    if not can_make_namespaces():
        print("multihost: needs root to make network namespaces", file=sys.stderr)
        return 2
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="gplab-multihost-") as d:
        res = {"benchmark": "multihost", "throughput": throughput(Path(d) / "t", args.trials),
               "throughput_lossy": throughput(Path(d) / "l", args.trials, 0.1, 0.02),
               "requeue_after_link_cut": requeue(Path(d) / "r", args.cuts)}
    res["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                      "load_avg_1min": {"before": round(load, 2), "after": round(os.getloadavg()[0], 2)}}
    print(json.dumps(res, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
