"""Fuzz benchmark: thousands of broken messages against a real orchestrator process; does the lab stay up?

Starts ``python -m orchestrator orchestrator`` on a fresh loopback port and data dir, sets up the
fuzzer's ids (``benchmarks/fuzzing/``: an experiment with a recorded trial and a model, leases it handed
out), and sends ``--messages`` messages drawn by Hypothesis from ``--seed``: every endpoint's valid
examples, mutated (NaN/Infinity tokens, huge and negative numbers, wrong types, 100k strings, nesting
1000 deep, unknown and missing keys, truncated payloads, random bytes, empty payloads), plus
``--oversize`` payloads just over the message bound. Each answer must be a reply of the endpoint's type
or a refusal with a clear code; anything else is a failure (listed with the payload's first bytes).

Afterwards: is the orchestrator process alive, does status still answer; then SIGTERM, ``gplab
orchestrator --check`` on the data dir (exit 0), the database reopened in this process (``Store`` +
``Engine``: nothing quarantined, every experiment readable), and the orchestrator started again briefly.

    python benchmarks/fuzz.py [--messages 10000] [--seed 0] [--oversize 2] [--no-rerun]

Prints JSON and writes ``benchmarks/results/fuzz.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harness import connect, free_port  # noqa: E402
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import seed as hypothesis_seed  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from benchmarks.fuzzing import Answer, Target, fuzz_one, oversize, reopen_problems, status_answers  # noqa: E402
from schemas.endpoints import ENDPOINTS  # noqa: E402

LEASE_TTL_S = 30.0
PROBE_EVERY = 1000


class Tally:
    """Answers by endpoint, kind and code; the failures with their payloads' first bytes."""

    def __init__(self) -> None:
        self.per_endpoint: dict[str, collections.Counter[str]] = {n: collections.Counter() for n in ENDPOINTS}
        self.by_kind: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
        self.failures: list[dict[str, Any]] = []
        self.seconds: list[float] = []

    def add(self, a: Answer) -> None:
        self.per_endpoint[a.endpoint]["sent"] += 1
        self.per_endpoint[a.endpoint][a.kind] += 1
        self.by_kind[a.kind][a.code] += 1
        self.seconds.append(a.seconds)
        if not a.ok:
            self.failures.append(a.record())

    @property
    def sent(self) -> int:
        return sum(c["sent"] for c in self.per_endpoint.values())

    def latency_ms(self) -> dict[str, float]:
        s = sorted(self.seconds)
        if not s:
            return {}
        return {"p50": round(s[len(s) // 2] * 1e3, 2), "p99": round(s[int(len(s) * 0.99)] * 1e3, 2),
                "max": round(s[-1] * 1e3, 2)}


class Orchestrator:
    """The orchestrator as a child process, logging to ``<tmp>/<name>.log``."""

    def __init__(self, tmp: Path, endpoint: str, data: Path, rerun: bool, name: str = "orchestrator") -> None:
        self.log = tmp / f"{name}.log"
        argv = [sys.executable, "-m", "orchestrator", "orchestrator", "--listen", endpoint, "--data-dir", str(data),
                "--lease-ttl", str(LEASE_TTL_S), "--max-running-experiments", "100000"]
        if not rerun:
            argv.append("--no-rerun")
        env = dict(os.environ, PYTHONUNBUFFERED="1", GPLAB_LOG="WARNING")
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env,
                                         start_new_session=True)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM and wait; the exit code (``None``: it had to be killed)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return None

    def log_counts(self) -> dict[str, int]:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return {"unexpected_errors": text.count("unexpected error handling"), "tracebacks": text.count("Traceback"),
                "engine_died": text.count("the engine thread died"), "commit_failed": text.count("commit failed")}


def fuzz(target: Target, tally: Tally, messages: int, seed: int, orch: Orchestrator,
         probes: list[dict[str, Any]]) -> list[str]:
    """Send ``messages`` Hypothesis-drawn messages (in as many runs as it takes); returns harness errors."""
    errors: list[str] = []
    stop = False

    def one(data: st.DataObject) -> None:
        nonlocal stop
        if stop or tally.sent >= messages:
            return
        try:
            tally.add(fuzz_one(target, data.draw))
        except Exception as e:  # the fuzzer's own set-up calls failed (the orchestrator is gone?)
            errors.append(f"{type(e).__name__}: {e}"[:300])
            stop = len(errors) >= 20 or not orch.alive()
        if tally.sent % PROBE_EVERY == 0:
            probe = {"after": tally.sent, "alive": orch.alive(), "status": status_answers(target.session)}
            probes.append(probe)
            stop = stop or not probe["alive"]

    run = 0
    while tally.sent < messages and not stop:
        before = tally.sent
        batch = settings(max_examples=messages - tally.sent, database=None, deadline=None, phases=[Phase.generate],
                         suppress_health_check=list(HealthCheck))(given(st.data())(one))
        hypothesis_seed(seed * 1000 + run)(batch)()
        run += 1
        if tally.sent == before:
            errors.append(f"hypothesis run {run} sent nothing; stopping at {tally.sent} messages")
            break
    return errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--oversize", type=int, default=2, help="payloads over the message bound (~90 MB each)")
    ap.add_argument("--no-rerun", action="store_true", help="run the orchestrator without Rerun telemetry")
    ap.add_argument("--keep", action="store_true", help="keep the temporary data dir and logs")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "fuzz.json")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="gplab-fuzz-"))
    data = tmp / "data"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    load_before = os.getloadavg()[0]
    orch = Orchestrator(tmp, endpoint, data, rerun=not args.no_rerun)
    tally = Tally()
    probes: list[dict[str, Any]] = []
    res: dict[str, Any] = {"messages_requested": args.messages, "seed": args.seed, "rerun": not args.no_rerun}
    try:
        lab = connect(endpoint)
        target = Target(lab.session, lease_ttl_s=LEASE_TTL_S).setup()
        t0 = time.perf_counter()
        errors = fuzz(target, tally, args.messages, args.seed, orch, probes)
        fuzz_s = time.perf_counter() - t0
        fuzzed = tally.sent
        for k in range(args.oversize):
            name, variant = [("complete", "rollout-done"), ("submit", "bare-random")][k % 2]
            tally.add(target.send(name, oversize(target.example(name, variant))))
        res |= {
            "messages_sent": tally.sent,
            "oversize_sent": tally.sent - fuzzed,
            "fuzz_s": round(fuzz_s, 1),
            "messages_per_s": round(fuzzed / fuzz_s, 1) if fuzz_s > 0 else None,
            "latency_ms": tally.latency_ms(),
            "setup_calls": target.setup_calls,
            "per_endpoint": {n: dict(c) for n, c in tally.per_endpoint.items()},
            "answers": {kind: dict(sorted(c.items())) for kind, c in sorted(tally.by_kind.items())},
            "failures": len(tally.failures),
            "failures_first": tally.failures[:50],
            "harness_errors": errors,
            "probes": probes,
            "alive_after_fuzz": orch.alive(),
            "status_after_fuzz": status_answers(lab.session) or "ok",
        }
        lab.close()
    finally:
        res["exit_code_on_sigterm"] = orch.stop()
        res["orchestrator_log"] = orch.log_counts()
    check = subprocess.run([sys.executable, "-m", "orchestrator", "orchestrator", "--check", "--data-dir", str(data)],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    res["check"] = {"exit_code": check.returncode, "output": (check.stdout + check.stderr).strip().splitlines()[-5:]}
    res["reopen_problems"] = reopen_problems(data)
    again = Orchestrator(tmp, endpoint, data, rerun=False, name="orchestrator-restart")
    try:
        lab = connect(endpoint)
        experiments = lab.experiments()
        res["restart"] = {"status": status_answers(lab.session) or "ok", "experiments": len(experiments),
                          "quarantined": sum(1 for e in experiments if e.state == "quarantined")}
        lab.close()
    except Exception as e:
        res["restart"] = {"status": f"{type(e).__name__}: {e}"}
    finally:
        res["restart"]["exit_code_on_sigterm"] = again.stop()
        res["restart"]["log"] = again.log_counts()
    res["clean"] = (res.get("failures") == 0 and res.get("alive_after_fuzz") is True
                    and res.get("status_after_fuzz") == "ok" and res["exit_code_on_sigterm"] == 0
                    and res["check"]["exit_code"] == 0 and not res["reopen_problems"]
                    and res["restart"].get("status") == "ok" and res["restart"].get("quarantined") == 0)
    res["load_avg_1min"] = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
    res["cpus"] = os.cpu_count()
    res["python"] = platform.python_version()
    res["platform"] = platform.platform()
    if args.keep:
        res["tmp"] = str(tmp)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(res, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
